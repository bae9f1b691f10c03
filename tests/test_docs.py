"""The domain pages of docs/: each names a problems package, and the code they name exists."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted(p for p in (ROOT / "docs").glob("*.md") if (ROOT / "problems" / p.stem).is_dir())
DOTTED = re.compile(r"`([a-z_]+(?:\.[A-Za-z_]\w*)+)`")


def _names(page: Path) -> list[str]:
    return [m.group(1).split("(")[0] for m in DOTTED.finditer(page.read_text())]


def test_the_supply_chain_specification_is_a_page():
    assert ROOT / "docs" / "supply_chain.md" in PAGES
    package = importlib.import_module("ohio_opt.problems.supply_chain")
    assert "docs/supply_chain.md" in (package.__doc__ or "")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_code_named_on_a_domain_page_exists(page):
    package = f"ohio_opt.problems.{page.stem}"
    checked = 0
    for name in _names(page):
        head, *rest = name.split(".")
        if head == "ohio_opt":
            continue
        obj = importlib.import_module(f"{package}.{head}")
        for part in rest:
            obj = getattr(obj, part)
        checked += 1
    assert checked, f"{page.name} names no code of {package}"


def test_supply_chain_page_names_the_variants_and_behaviour_policies():
    from ohio_opt.problems import supply_chain as sc

    text = (ROOT / "docs" / "supply_chain.md").read_text()
    for variant in sc.VARIANTS:
        assert f'`"{variant}"`' in text
    for policy in ("heuristic", "heuristic_tuned"):
        assert policy in sc.BEHAVIOUR_POLICIES and f'`"{policy}"`' in text


# docs/experiments.md's table of example scripts: `examples/<domain>.py ... [--preset a\|b]`.
PRESET_ROW = re.compile(r"`examples/(\w+)\.py [^`]*\[--preset ([\w\\|.-]+)\]")


def test_the_presets_the_examples_table_lists_are_the_domains():
    rows = dict(PRESET_ROW.findall((ROOT / "docs" / "experiments.md").read_text()))
    assert {"reacher", "robosuite", "vehicle_routing"} <= set(rows)
    for name, listed in rows.items():
        named = [p for p in listed.split("\\|") if p != "..."]
        presets = importlib.import_module(f"ohio_opt.problems.{name}.experiment").PRESETS
        assert set(named) <= set(presets), f"{name}: {set(named) - set(presets)} no preset"
        if "..." not in listed:  # a complete list names every preset
            assert set(named) == set(presets), f"{name}: {set(presets) - set(named)} unlisted"
