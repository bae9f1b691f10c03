"""The result blocks of README.md and of the domain pages are what the store renders
(``ohio results readme --check``)."""

from __future__ import annotations

from pathlib import Path

from ohio_opt.experiments import Store, domains
from ohio_opt.experiments.readme import SUMMARY, blocks, render_summary, stale_blocks

ROOT = Path(__file__).resolve().parents[2]
PAGES = sorted((ROOT / "results").glob("*/README.md"))
FILES = [ROOT / "README.md", *PAGES]


def test_readme_blocks_agree_with_the_store():
    store = Store(ROOT / "results")
    seen = []
    for path in FILES:
        text = path.read_text()
        seen += blocks(text)
        assert stale_blocks(text, store) == [], (
            f"{path.relative_to(ROOT)} differs from the results store; run `ohio results "
            "readme` from the repository root")
    assert ("reacher", "paper-features") in seen
    # Every domain with stored results has its table on a domain page.
    on_pages = {name for page in PAGES for name, _ in blocks(page.read_text())}
    stored = {name for name in domains() if any((ROOT / "results" / name).glob("*/*.json"))}
    assert stored <= on_pages, f"no domain page holds the tables of {sorted(stored - on_pages)}"


def test_the_readme_summary_has_a_row_per_table_of_the_pages():
    store = Store(ROOT / "results")
    match = SUMMARY.search((ROOT / "README.md").read_text())
    assert match is not None, "README.md has no results:summary block"
    rows = [line for line in render_summary(store).splitlines()[2:] if line.startswith("|")]
    tables = [b for page in PAGES for b in blocks(page.read_text()) if ":" not in b[1]]
    assert len(rows) == len(tables) and len(tables) >= 6
    for (name, preset), row in zip(tables, rows, strict=True):
        assert row.startswith(f"| {name} | `{preset}` |"), row
        page = row.rsplit("](", 1)[1].split(")")[0]
        assert (ROOT / page).is_file(), page
        assert "holds" in row or "undetermined" in row or "no claims" in row
