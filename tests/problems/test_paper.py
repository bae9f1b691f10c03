"""The paper's published tables: complete, keyed by our tables' labels."""

from __future__ import annotations

import pytest

from ohio_opt.problems import paper
from ohio_opt.problems.reacher.experiment import COLUMNS as REACHER_COLUMNS
from ohio_opt.problems.reacher.experiment import ROWS as REACHER_ROWS

NINE = ["behaviour", *(f"{k} {a}" for k in ("E2E", "OHIO") for a in ("SAC", "BC", "IQL", "CQL"))]


def test_table4_every_row_and_column_of_the_paper():
    rows = [f"{city} {p}" for city in ("nyc_brooklyn", "shenzhen_downtown_west")
            for p in ("INF", "DTV", "PROP", "DISP")]
    assert set(paper.TABLE4) == {(r, c) for r in rows for c in NINE}
    assert str(paper.TABLE4["nyc_brooklyn INF", "OHIO CQL"]) == "93.0 ± 1.7"
    assert paper.TABLE4["shenzhen_downtown_west DISP", "behaviour"] == paper.PaperCell(73.5, 2.6)
    # SAC is trained once per city: the same figure on every NYC row.
    assert len({paper.TABLE4[f"nyc_brooklyn {p}", "E2E SAC"] for p in
                ("INF", "DTV", "PROP", "DISP")}) == 1


def test_table5_rows_and_the_transfer_row_without_sac():
    rows = ["1W3S-Heur", "1W3S-MPC", "1W10S-Heur", "1W10S-MPC"]
    for r in rows:
        assert all((r, c) in paper.TABLE5 for c in NINE)
    cap = "1W10S-MPC -> CAP"
    assert {c for (r, c) in paper.TABLE5 if r == cap} == set(NINE) - {"E2E SAC", "OHIO SAC"}
    assert paper.cell_text(paper.TABLE5, cap, "OHIO SAC") == "–"
    assert paper.cell_text(paper.TABLE5, "1W10S-Heur", "E2E IQL") == "4.54 ± 4.8"
    assert paper.TABLE5[cap, "E2E CQL"].mean == -2110.0


def test_table1_uses_our_reacher_labels():
    assert {r for r, _ in paper.TABLE1} == set(REACHER_ROWS)
    assert {c for _, c in paper.TABLE1} <= set(REACHER_COLUMNS)
    # HR inverts with the true model, the E2E rows with the learned one.
    assert ("HR", "numerical") in paper.TABLE1 and ("HR", "numerical (learned)") not in paper.TABLE1
    assert ("E2E", "analytic (learned)") in paper.TABLE1 and ("E2E", "analytic") not in paper.TABLE1
    assert paper.TABLE1["E2E-10S", "regularised analytic (learned)"] == paper.PaperCell(93.3, 26.9)


def test_runtime_and_robosuite_tables():
    assert paper.RUNTIME["OHIO", 90_000] == paper.PaperCell(14.90, 0.25)
    assert paper.RUNTIME["MPC-Oracle (T = 12)", 10_000].mean == 45.21
    assert len(paper.RUNTIME) == 16
    assert paper.TABLE2["modified damping", "Door IQL"] == paper.PaperCell(2.9, 2.2)
    assert paper.TABLE3["Door reduced data", "HRL joint goal"].mean == 72.7
    assert ("Door reduced data", "Observed State") not in paper.TABLE3


def test_tables_are_read_only():
    with pytest.raises(TypeError):
        paper.TABLE5["1W3S-MPC", "OHIO BC"] = paper.PaperCell(0, 0)  # type: ignore[index]
