"""Convergence of a learner cell from its validation curve, and the record that keeps it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ohio_opt.errors import InputError
from ohio_opt.experiments import Cell, CellOutcome, Options, Store
from ohio_opt.experiments.convergence import (
    MIN_POINTS,
    Convergence,
    assess,
    validation_interval,
)


def _curve(scores, every=100):
    return [[i * every, float(v)] for i, v in enumerate(scores)]


def test_a_plateau_is_converged():
    rng = np.random.default_rng(0)
    rise = 100 * (1 - np.exp(-np.arange(9) / 1.2))
    got = assess(_curve(rise + rng.normal(0, 1.5, 9)))
    assert got == Convergence(True, got.reason, got.margin)
    assert got.converged is True and "within" in got.reason


def test_a_flat_noisy_curve_is_converged_on_the_scores_scale():
    # Converged before the first validation: the curve is noise around one level, 1.8
    # points wide on a normalised scale of 100.
    flat = _curve([50.2, 49.1, 50.8, 49.7, 50.5, 49.4, 50.1, 50.9, 49.6])
    got = assess(flat, scale=100.0)
    assert got.converged is True and "flat" in got.reason
    # Without a scale its noise spans its range: nothing could show in it.
    assert assess(flat).converged is None and "too noisy" in assess(flat).reason
    with pytest.raises(InputError, match="scale"):
        assess(flat, scale=0.0)


def test_a_policy_that_stays_at_zero_is_flat_hence_converged():
    # robosuite Door, Observed State (raw returns; 100 points are 403): never learns, and
    # its curve wanders by 0.2 normalised points, which is no reason to train on.
    curve = _curve([1.2, 2.1, 1.8, 1.6, 1.6, 1.6, 1.5, 1.6, 1.6, 1.7, 1.6], every=10_000)
    assert assess(curve).converged is False  # without the scale: 0.5 below its best
    got = assess(curve, scale=403.0)
    assert got.converged is True and "flat" in got.reason


def test_a_collapse_inside_the_noise_is_not_called_converged():
    # A supply-chain OHIO BC curve (raw returns; 100 points are 13,282): level to 5,000
    # updates, then swings of thousands. Its noise estimate spans the whole range, so the
    # plateau test could not fail on it: unknown, not converged.
    curve = _curve([79, 57, 235, -340, -6179, -3381, -7910, -431], every=2500)
    got = assess(curve, scale=13282.0)
    assert got.converged is None and "too noisy to judge" in got.reason
    assert got.margin is not None and got.margin >= 235 + 7910
    out = CellOutcome(scores=[-2567.6], reference=13282.0, validation_curve=curve)
    assert out.score_scale == 13282.0 and out.converged is None


def test_a_rising_curve_is_not_converged():
    got = assess(_curve([0, 10, 20, 30, 40, 50, 60, 70, 80]))
    assert got.converged is False and "rising" in got.reason


def test_a_curve_still_rising_at_its_end_is_not_converged():
    # Flat, then a climb in the last third.
    got = assess(_curve([10, 11, 10, 11, 10, 12, 30, 50, 70]))
    assert got.converged is False and "rising" in got.reason


def test_a_curve_that_dropped_from_its_best_is_not_converged():
    got = assess(_curve([0, 40, 80, 95, 100, 96, 70, 55, 40]))
    assert got.converged is False and "below the best" in got.reason


def test_too_short_a_curve_is_unknown():
    got = assess(_curve([0, 50, 60, 61, 60]))
    assert got.converged is None and str(MIN_POINTS) in got.reason
    assert assess(None).converged is None and assess([]).converged is None


def test_a_constant_curve_is_converged():
    assert assess(_curve([3.0] * 8)).converged is True


def test_bad_curves_are_refused():
    with pytest.raises(InputError, match="increasing"):
        assess([[0, 1.0], [10, 2.0], [5, 3.0], [20, 1.0], [30, 1.0], [40, 1.0]])
    with pytest.raises(InputError, match="finite"):
        assess(_curve([0, 1, 2, float("nan"), 4, 5]))
    with pytest.raises(InputError, match=r"\[step, score\]"):
        assess([1.0, 2.0, 3.0])


def test_the_plateau_test_rarely_calls_noise_unconverged():
    # A policy that converged before the first point: its curve is noise. The margin's
    # noise term keeps false alarms rare.
    rng = np.random.default_rng(1)
    verdicts = [assess(_curve(rng.normal(0, 1, 9)), scale=100.0).converged
                for _ in range(400)]
    assert np.mean([v is True for v in verdicts]) > 0.85


def test_validation_interval_gives_the_points_asked_for():
    assert validation_interval(1000) == 125
    assert validation_interval(20, 8) == 3
    assert validation_interval(3, 8) == 1
    with pytest.raises(InputError):
        validation_interval(0)


def test_the_outcome_fills_converged_from_its_curve_and_the_store_keeps_both(tmp_path):
    curve = _curve([0, 40, 80, 95, 100, 99, 100, 98, 100])
    out = CellOutcome(scores=[1.0, 2.0], validation_curve=curve, learner=True)
    assert out.converged is True and out.validation_curve == curve
    assert CellOutcome(scores=[1.0]).converged is None
    assert CellOutcome(scores=[1.0]).learner is None
    assert CellOutcome(scores=[1.0], learner=False).converged is None
    cell = Cell("toy", "A", "OHIO BC", "OHIO", "BC", 0, "quick", Options({}))
    store = Store(tmp_path)
    path = store.save(cell, out, 1.0)
    data = json.loads(path.read_text())
    assert data["validation_curve"] == curve and data["converged"] is True
    assert data["learner"] is True
    back = store.load(cell)
    assert back is not None
    assert back.outcome.validation_curve == curve and back.outcome.converged is True
    assert back.outcome.learner is True
    assert "validation_curve" not in back.info


def test_a_stored_verdict_is_assessed_again_unless_the_domain_gave_it(tmp_path):
    cell = Cell("toy", "A", "OHIO BC", "OHIO", "BC", 0, "quick", Options({}))
    noisy = _curve([79, 57, 235, -340, -6179, -3381, -7910, -431])
    store = Store(tmp_path)
    # A record written under an older rule that called the noisy curve converged ...
    path = store.save(cell, CellOutcome(scores=[1.0], reference=13282.0,
                                        validation_curve=noisy), 1.0)
    data = json.loads(path.read_text())
    assert data["converged"] is None and "converged_given" not in data
    data["converged"] = True
    path.write_text(json.dumps(data))
    # ... reads back with today's verdict,
    assert store.load(cell).outcome.converged is None
    # while a verdict the domain gave is kept, and said to be given.
    given = CellOutcome(scores=[1.0], reference=13282.0, validation_curve=noisy,
                        converged=False)
    data = json.loads(store.save(cell, given, 1.0).read_text())
    assert data["converged"] is False and data["converged_given"] is True
    back = store.load(cell).outcome
    assert back.converged is False and back.convergence.reason == "given by the domain"


def test_a_record_without_a_curve_reads_back_as_unknown(tmp_path):
    cell = Cell("toy", "A", "OHIO BC", "OHIO", "BC", 0, "quick", Options({}))
    store = Store(tmp_path)
    path = store.save(cell, CellOutcome(scores=[1.0]), 1.0)
    data = json.loads(path.read_text())
    for key in ("validation_curve", "converged", "learner"):
        data.pop(key, None)
    path.write_text(json.dumps(data))
    back = store.load(cell)
    assert back is not None and back.outcome.converged is None
    assert back.outcome.validation_curve is None and back.outcome.learner is None


def test_a_quick_vehicle_routing_cell_validates_on_episodes_disjoint_from_evaluation(
        monkeypatch):
    # The cheapest learner cell of the domains: a quick OHIO BC cell of Table 4.
    import torch

    from ohio_opt.experiments import CellContext
    from ohio_opt.problems.vehicle_routing import agents as vra
    from ohio_opt.problems.vehicle_routing import experiment as vrx
    from ohio_opt.problems.vehicle_routing.collect import SEED_STRIDE

    calls: list[tuple[int, int]] = []
    real = vra.agent_returns

    def spy(kind, learner, city, episodes, seed):
        calls.append((episodes, seed))
        return real(kind, learner, city, episodes, seed)

    monkeypatch.setattr(vra, "agent_returns", spy)
    torch.set_num_threads(1)
    d = vrx.DOMAIN
    cell = d.cells("quick", rows=["nyc_brooklyn INF"], columns=["OHIO BC"])[0]
    b = d.preset("quick")
    out = d.run_cell(cell, CellContext(cell, b))
    steps = [s for s, _ in out.validation_curve]
    every = validation_interval(b["bc_updates"])
    assert steps == [*range(0, b["bc_updates"], every), b["bc_updates"]]
    assert len(steps) >= MIN_POINTS and out.learner is True
    assert out.converged == assess(out.validation_curve, out.score_scale).converged
    assert out.converged is not None
    # Every validation ran on the validation stream, the one evaluation on the evaluation
    # stream; their episodes (seed * SEED_STRIDE + i) never meet.
    validation = {s for _, s in calls[:-1]}
    assert validation == {vrx.VALIDATION_SEED} and calls[-1][1] == vrx.EVAL_SEED
    assert len(calls) == len(steps) + 1
    val_eps = {vrx.VALIDATION_SEED * SEED_STRIDE + i for i in range(b["validation_episodes"])}
    eval_eps = {vrx.EVAL_SEED * SEED_STRIDE + i for i in range(b["eval_episodes"])}
    assert not val_eps & eval_eps
    behaviour = d.cells("quick", rows=["nyc_brooklyn INF"], columns=["behaviour"])[0]
    beh = d.run_cell(behaviour, CellContext(behaviour, b))
    assert beh.learner is False and beh.validation_curve is None and beh.converged is None


def test_the_outcome_gives_its_convergence_with_the_reason():
    rising = CellOutcome(scores=[1.0], validation_curve=_curve(range(9)), learner=True)
    assert rising.convergence.converged is False and "rising" in rising.convergence.reason
    assert "no learner" in CellOutcome(scores=[1.0], learner=False).convergence.reason
    unknown = CellOutcome(scores=[1.0], learner=True).convergence
    assert unknown.converged is None and "no validation curve" in unknown.reason
    short = CellOutcome(scores=[1.0], validation_curve=_curve([1, 2, 3]), learner=True)
    assert short.converged is None and "at least 6" in short.convergence.reason
