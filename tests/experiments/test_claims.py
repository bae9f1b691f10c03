"""Three-valued claims: the rule, the paper's own numbers, the level conditions, rendering."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import pytest

from ohio_opt.experiments import CellOutcome, Store, build_table, domain, domains, render_markdown
from ohio_opt.experiments.claims import (
    FAILS,
    HOLDS,
    NEAR_POINTS,
    UNDETERMINED,
    Figure,
    above,
    all_of,
    at_least,
    at_least_count,
    near,
)
from ohio_opt.experiments.store import CellRecord
from ohio_opt.experiments.table import Entry, ResultTable

from .toy_domain import DOMAIN as TOY

ROOT = Path(__file__).resolve().parents[2]
STORE = Store(ROOT / "results")


def fig(mean, se=1.0, seeds=3, converged=True, label="x"):
    return Figure(label, mean, se, seeds, converged)


def with_convergence(table: ResultTable, converged: bool | None = True) -> ResultTable:
    """``table`` as if every record said its learner converged (or did not), claims redone."""
    out = dataclasses.replace(table, entries={
        k: dataclasses.replace(e, converged=converged) for k, e in table.entries.items()})
    out.claims = list(domain(table.domain).claims(out))
    return out


def by_name(table: ResultTable):
    return {c.claim.split(" (")[0]: c for c in table.claims}


# ------------------------------------------------------------------------------- the rule
def test_a_comparison_holds_only_on_converged_cells_of_three_seeds_beyond_the_spread():
    assert above(fig(60), fig(50)).outcome == HOLDS             # 10 > 2·√2
    assert above(fig(50), fig(60)).outcome == FAILS
    close = above(fig(52), fig(50))                            # 2 < 2·√2: within the spread
    assert close.outcome == UNDETERMINED and close.lean is True
    assert close.reasons == ("difference within the seeds' spread",)
    one = above(fig(90, math.inf, 1), fig(10, math.inf, 1))
    assert one.outcome == UNDETERMINED and one.lean is True
    assert one.reasons == ("1 seed, fewer than 3",)
    assert above(fig(90, seeds=2), fig(10)).reasons == ("2 seeds, fewer than 3",)
    unknown = above(fig(90, converged=None), fig(10))
    assert unknown.outcome == UNDETERMINED and unknown.reasons == ("convergence unknown",)
    assert above(fig(10, converged=False), fig(90)).reasons == ("cells not converged",)
    # The paper's numbers: exact and converged, decided by the point estimates.
    assert above(Figure("a", 80.0), Figure("b", 79.9)).outcome == HOLDS
    assert at_least(Figure("a", 80.0), Figure("b", 80.0)).outcome == HOLDS
    assert above(Figure("a", 80.0), Figure("b", 80.0)).outcome == FAILS


def test_near_is_within_five_points_or_two_standard_errors():
    assert near(fig(100, 0.5), fig(96, 0.5)).outcome == HOLDS
    assert near(fig(100, 0.5), fig(92, 0.5)).outcome == FAILS     # 8 > max(5, 1.4)
    # A wide spread leaves it open instead of stretching the tolerance.
    wide = near(fig(100, 10.0), fig(92, 10.0))
    assert wide.outcome == UNDETERMINED and wide.lean is False
    assert near(fig(100, 10.0), fig(40, 10.0)).outcome == FAILS   # 60 > 2·√200
    assert NEAR_POINTS == 5.0


def test_combinations():
    h, f, u = above(fig(60), fig(50)), above(fig(50), fig(60)), above(fig(52), fig(50))
    assert all_of([h, h]).outcome == HOLDS
    assert all_of([h, u]).outcome == UNDETERMINED
    assert all_of([u, f]).outcome == FAILS
    assert all_of([None, None]) is None
    assert at_least_count([h, h, u], 2).outcome == HOLDS
    assert at_least_count([h, f, f], 2).outcome == FAILS
    assert at_least_count([h, u, f], 2).outcome == UNDETERMINED
    # A missing part leaves the count open unless the others decide it.
    open_ = at_least_count([h, h, None], 3)
    assert open_.outcome == UNDETERMINED and "1 of the 3 entries missing" in open_.reasons
    assert at_least_count([h, f, None], 3).outcome == FAILS


# ------------------------------------------------------------------------- paper numbers
#: Claims the paper gives no numbers for: its transfer result is a figure, its tables
#: print no constraint-violation counts.
NO_PAPER_NUMBERS = {("vehicle_routing_transfer", "fine-tuning improves on the zero-shot "
                     "transfer"),
                    ("vehicle_routing_transfer", "the policy stays above the behaviour "
                     "policy throughout fine-tuning"),
                    ("supply_chain", "zero constraint violations for OHIO")}


@pytest.mark.parametrize("name", domains())
def test_every_claim_holds_on_the_papers_own_numbers(name):
    dom = domain(name)
    # An empty table of ours: the paper's verdict does not depend on it.
    empty = ResultTable(name, "none", (), (), {}, {}, "", dom.spread, 0.0)
    checks = dom.claims(empty)
    assert checks, f"{name} states no claims"
    for c in checks:
        assert c.verdict == "not checked", c.claim
        key = (name, c.claim.split(" (")[0])
        expected = "not checked" if key in NO_PAPER_NUMBERS else HOLDS
        assert c.paper_verdict == expected, f"{name}: {c.claim}: paper {c.paper_verdict}"
    # Stored tables give the same paper verdicts.
    for preset in STORE.presets(name):
        stored = build_table(dom, STORE, preset)
        assert [c.paper_verdict for c in stored.claims] == [c.paper_verdict for c in checks]


def test_claims_restated_as_what_the_paper_shows():
    vr = {c.claim.split(" (")[0]: c for c in domain("vehicle_routing").claims(
        ResultTable("vehicle_routing", "none", (), (), {}, {}, "", "seeds", 0.0))}
    count = vr["OHIO >= E2E with the same algorithm in at least 29 of 32 cells"].paper
    assert count is not None and count.text.startswith("29 of 32 by the point estimates")
    assert "shenzhen_downtown_west INF OHIO BC 87.0 vs E2E 90.1" in count.text


# ------------------------------------------------------------------- robosuite as stored
def test_robosuite_door_damping_as_stored_is_not_a_hold():
    table = build_table(domain("robosuite"), STORE, "reduced")
    damping = by_name(table)["Door: under the modified damping OHIO keeps its level while "
                             "IQL collapses"]
    # OHIO fell from 107.8 to 51.0: it did not keep its level.
    assert damping.verdict == UNDETERMINED and damping.lean is False
    assert damping.reasons == ("convergence unknown",)
    assert damping.paper_verdict == HOLDS
    # Were the cells converged, the drop is beyond the seeds' spread: it does not hold.
    assert by_name(with_convergence(table))[damping.claim.split(" (")[0]].verdict == FAILS


def test_robosuite_near_uses_a_constant_tolerance():
    table = build_table(domain("robosuite"), STORE, "reduced")
    door = by_name(table)["Door: OHIO ≈ IQL under the original controller"]
    assert door.verdict == UNDETERMINED            # was "holds" at a 57.3-point tolerance
    assert "difference within the seeds' spread" in door.reasons
    # Tight seeds 8 points apart: not ≈ (the old max(2 × std, 10) tolerance passed it).
    tight = dataclasses.replace(table, entries=dict(table.entries))
    for column, mean in (("Door OHIO", 100.0), ("Door IQL", 92.0)):
        tight.entries[("original", column)] = dataclasses.replace(
            table.entries[("original", column)], mean=mean, std=0.5, std_seeds=0.5,
            converged=True)
    check = by_name(dataclasses.replace(tight, claims=domain("robosuite").claims(tight)))
    assert check["Door: OHIO ≈ IQL under the original controller"].verdict == FAILS


def test_robosuite_stiffness_and_hrl_claims_read_levels():
    table = with_convergence(build_table(domain("robosuite"), STORE, "reduced"))
    claims = by_name(table)
    stiff = claims["Door: under the modified stiffness OHIO keeps its level while IQL "
                   "collapses"]
    assert stiff.lean is False and stiff.paper_verdict == HOLDS   # ours 45.1 vs 43.1
    assert "Lift: under the modified stiffness OHIO keeps its level and stays above IQL" in claims
    # HRL-joint collapsed (Lift 5.6): beating it is not the paper's claim.
    hrl = claims["Lift: OHIO beats a working joint-goal HRL"]
    assert hrl.verdict == FAILS and "Lift HRL-joint 5.6 (works at 60)" in hrl.text


def test_supply_chain_sac_needs_the_behaviour_level():
    table = build_table(domain("supply_chain"), STORE, "wide-ours")
    sac = [c for c in table.claims if c.claim.startswith("OHIO SAC >= E2E SAC")][0]
    # -35.0 vs -101.5 both far below the behaviour policy's 97.7: not the paper's claim.
    assert sac.lean is False and sac.verdict == UNDETERMINED
    assert "1 seed, fewer than 3" in sac.reasons and sac.paper_verdict == HOLDS


def test_vehicle_routing_e2e_sac_must_collapse():
    table = with_convergence(build_table(domain("vehicle_routing"), STORE, "reduced"))
    sac = [c for c in table.claims if c.claim.startswith("E2E SAC collapses")][0]
    # The reduced store holds no research E2E SAC record: OHIO SAC keeping its level
    # cannot carry the claim alone.
    assert sac.verdict == UNDETERMINED and sac.lean is False
    assert "1 of the 2 parts missing" in sac.reasons
    assert "E2E SAC" not in sac.text and "OHIO SAC" in sac.text


def test_a_conjunction_with_a_missing_part_does_not_hold():
    holds = at_least(Figure("a", 10.0), Figure("b", 1.0))
    fails = at_least(Figure("b", 1.0), Figure("a", 10.0))
    assert holds.outcome == HOLDS and fails.outcome == FAILS
    assert all_of([holds, holds]).outcome == HOLDS
    missing = all_of([holds, None])
    assert missing.outcome == UNDETERMINED and missing.lean is False
    assert missing.reasons == ("1 of the 2 parts missing",)
    assert all_of([fails, None]).outcome == FAILS
    assert all_of([None, None]) is None


def test_transfer_reads_the_whole_fine_tuning_curve():
    table = build_table(domain("vehicle_routing_transfer"), STORE, "reduced")
    row = "PROP"
    entry = table.get(row, "fine-tuned")
    behaviour = table.get(row, "behaviour")
    assert entry is not None and behaviour is not None and entry.mean > behaviour.mean
    # The stored PROP curve stays above its behaviour policy; dip one mid-run point below.
    rec = entry.records[0]
    curve = list(rec.outcome.metrics["eval_scores"])
    assert min(curve) > behaviour.mean
    curve[1] = behaviour.mean - 10.0
    dipped = CellRecord(rec.cell, dataclasses.replace(
        rec.outcome, metrics={**rec.outcome.metrics, "eval_scores": curve}), rec.wall_seconds,
        rec.info)
    # The domain restricted to the one row (a claim over rows cannot hold with one missing).
    one_row = copy.copy(domain(table.domain))
    one_row.rows = (row,)
    only = dataclasses.replace(table, rows=(row,), entries={
        k: (dataclasses.replace(e, records=(dipped,)) if k == (row, "fine-tuned") else e)
        for k, e in table.entries.items() if k[0] == row})
    before = {c.claim.split(" (")[0]: c for c in one_row.claims(
        dataclasses.replace(only, entries={k: e for k, e in table.entries.items()
                                           if k[0] == row}))}
    after = {c.claim.split(" (")[0]: c for c in one_row.claims(only)}
    name = "the policy stays above the behaviour policy throughout fine-tuning"
    assert before[name].lean is True
    assert after[name].lean is False                       # the final score still above it
    assert f"lowest of {len(curve)} points {behaviour.mean - 10.0:.1f}" in after[name].text


# ------------------------------------------------------------------------------ rendering
def test_one_seed_prints_as_one_seed_never_plus_minus_zero():
    table = build_table(domain("supply_chain"), STORE, "wide-ours")
    md = render_markdown(table)
    assert "± 0.0" not in md
    assert "| 1W3S-Heur | 81.2 (1 seed) (81.7 ± 1.8) |" in md
    entry = table.get("1W3S-Heur", "behaviour")
    assert entry is not None
    assert dataclasses.replace(entry, spread="episodes", std=3.0).text() == "81.2 ± 3.0 (1 seed)"
    assert "paper: holds" in md and "**undetermined** (1 seed, fewer than 3" in md


def test_unconverged_cells_are_marked(tmp_path):
    cells = TOY.cells("quick")
    records = []
    for cell in cells:
        outcome = CellOutcome(scores=[49.0, 50.0, 51.0], reference=50.0)
        outcome.converged = cell.column != "E2E BC"  # type: ignore[attr-defined]
        records.append(CellRecord(cell, outcome, 1.0))

    class Stored:
        root = tmp_path

        def records(self, name, preset):
            return records

        def presets(self, name):
            return ["quick"]

    table = build_table(TOY, Stored(), "quick")  # type: ignore[arg-type]
    assert table.get("easy", "OHIO BC").converged is True
    assert table.get("easy", "E2E BC").converged is False
    md = render_markdown(table)
    assert "| easy | 100.0 ± 0.0 (98.0 ± 2.0) | 100.0 ± 0.0 † (90.0 ± 5.0) |" in md
    assert "† a seed's learner did not converge" in md
    assert "no convergence verdict" not in md
    assert "cells not converged" in md


def test_entry_text_and_json_carry_convergence():
    e = Entry("r", "c", 50.0, 1.0, 1.0, 2.0, (0, 1, 2), 12, None, None, converged=False)
    assert e.text() == "50.0 ± 1.0 †"
    assert e.to_dict()["converged"] is False
