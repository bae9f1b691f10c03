"""The README's result blocks are what the store renders (``ohio results readme --check``)."""

from __future__ import annotations

from pathlib import Path

from ohio_opt.experiments import Store, domains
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
    # Every domain with stored results has its table in the top-level README.
    top = {name for name, _ in blocks((ROOT / "README.md").read_text())}
    stored = {name for name in domains() if any((ROOT / "results" / name).glob("*/*.json"))}
    assert stored <= top, f"README.md lacks the tables of {sorted(stored - top)}"
