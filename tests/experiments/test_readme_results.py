"""The README's result blocks are what the store renders (``ohio results readme --check``)."""

from __future__ import annotations

from pathlib import Path

from ohio_opt.experiments import Store
from ohio_opt.experiments.readme import blocks, stale_blocks

ROOT = Path(__file__).resolve().parents[2]
FILES = [ROOT / "README.md", *sorted((ROOT / "results").glob("*/README.md"))]


def test_readme_blocks_agree_with_the_store():
    store = Store(ROOT / "results")
    seen = []
    for path in FILES:
        text = path.read_text()
        seen += blocks(text)
        assert stale_blocks(text, store) == [], (
            f"{path.relative_to(ROOT)} differs from the results store; run `ohio results "
            "readme` from the repository root")
    assert ("reacher", "paper") in seen
