"""The reacher LQR's cost weights calibrated from logged windows (``calibrate_lqr``): the
misspecified controllers of the E2E-10C / E2E-10S rows recovered from the LQR's logs."""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest

from ohio_opt import Trajectories
from ohio_opt.errors import DeclarationError, IdentifiabilityWarning, InputError
from ohio_opt.models.reacher_lqr import (
    ReacherLQR,
    batched_riccati_gains,
    clip_mask,
    lqr_window_policy,
    symbolic_riccati_gains,
)
from ohio_opt.problems.reacher import calibrate_lqr, collect, controller_state, lqr_windows
from ohio_opt.problems.reacher.experiment import controller_for_row
from ohio_opt.problems.reacher.experts import HR_GOAL_NOISE, hierarchical_expert

# Costs no other test or table uses: every diagonal entry its own weight.
HIDDEN = ReacherLQR(Q=(6.0, 15.0, 0.5, 2.0), R=(0.3, 0.05))


def _weights(lqr: ReacherLQR) -> np.ndarray:
    return np.array(lqr.Q + lqr.R)


def _logs(lqr: ReacherLQR, seed: int, steps: int) -> Trajectories:
    # Two episodes of the hierarchical expert (noisy goals) under ``lqr``.
    return collect(hierarchical_expert(lqr, goal_noise=HR_GOAL_NOISE, seed=seed), episodes=2,
                   seed=seed, steps=steps)


@pytest.fixture(scope="module")
def paper_logs():
    return _logs(ReacherLQR(), 0, 100)  # 40 windows


@pytest.fixture(scope="module")
def hidden_logs():
    # 400 windows: on 40 the fit from E2E-10S's costs settles in a local minimum.
    return _logs(HIDDEN, 5, 1000)


def test_symbolic_gains_and_window_policy_are_the_numeric_controller(rng, paper_logs):
    lqr = HIDDEN
    A, B = lqr.linearise(rng.standard_normal((3, 4)))
    As, Bs = ca.SX.sym("A", 4, 4), ca.SX.sym("B", 4, 2)
    Qs, Rs = ca.SX.sym("Q", 4), ca.SX.sym("R", 2)
    gains = ca.Function("gains", [As, Bs, Qs, Rs], symbolic_riccati_gains(As, Bs, Qs, Rs, 5))
    K = batched_riccati_gains(A, B, np.diag(lqr.Q), np.diag(lqr.R), 5)
    for i in range(3):
        for t, Kt in enumerate(gains(A[i], B[i], lqr.Q, lqr.R)):
            np.testing.assert_allclose(np.array(Kt), K[i, t], rtol=1e-12, atol=1e-12)
    # The window policy reproduces every logged action of the expert from its true goal.
    states, actions, params, starts = lqr_windows(paper_logs)
    assert states.shape == (40, 20) and actions.shape == (40, 10) and params["clip_mask"].any()
    goals = paper_logs.true_goals[starts]
    paper = ReacherLQR()
    linear = lqr_window_policy().evaluate(states, goals,
                                          params={**params, **paper.cost_params(40)})
    logged = lqr_window_policy(log_costs=True).evaluate(states, goals, params={
        **params, **{f"log_{k}": np.log(v) for k, v in paper.cost_params(40).items()}})
    np.testing.assert_allclose(linear, actions, atol=1e-12)
    np.testing.assert_allclose(logged, actions, atol=1e-12)
    np.testing.assert_array_equal(clip_mask([[1.0, -1.0, 0.3]]), [[1.0, 1.0, 0.0]])


@pytest.mark.parametrize("row", ["E2E-10C", "E2E-10S"])
def test_the_misspecified_rows_controller_is_calibrated_back_to_the_paper_lqr(row, paper_logs):
    start = controller_for_row(row)
    lqr, result = calibrate_lqr(paper_logs, start)
    assert result.converged and len(result.goals) == 40
    # The common scale is not identifiable and is reported so, the rest is.
    assert result.rank == 5 and len(result.unidentified) == 1
    assert result.names == ("log_Q[0]", "log_Q[1]", "log_Q[2]", "log_Q[3]", "log_R[0]",
                            "log_R[1]")
    direction = result.null_space[:, 0]
    np.testing.assert_allclose(np.abs(direction), np.full(6, 1 / np.sqrt(6)), atol=1e-6)
    # The weights are the paper's times one factor: the starting weights' geometric mean.
    truth, began = _weights(ReacherLQR()), _weights(start)
    factor = np.exp(np.mean(np.log(began)) - np.mean(np.log(truth)))
    np.testing.assert_allclose(_weights(lqr), factor * truth, rtol=1e-6)
    assert np.all(np.isfinite(result.theta_std))
    # Every logged action is reproduced; the goals (offsets from the window's first
    # state) of the windows where no action saturates (elsewhere a goal is not unique)
    # are the ones the expert tracked.
    assert np.abs(result.residuals).max() < 1e-8
    _, _, params, starts = lqr_windows(paper_logs)
    free = params["clip_mask"].sum(axis=1) == 0
    assert free.sum() >= 20
    x0 = controller_state(paper_logs.observations[starts])
    np.testing.assert_allclose(result.goals.goals[free] + x0[free],
                               paper_logs.true_goals[starts][free], atol=1e-6)


@pytest.mark.parametrize("row", ["E2E", "E2E-10C", "E2E-10S"])
def test_weights_no_table_uses_are_recovered_from_each_rows_costs(row, hidden_logs):
    lqr, result = calibrate_lqr(hidden_logs, controller_for_row(row))
    assert result.converged and result.rank == 5 and len(result.goals) == 400
    ratio = _weights(lqr) / _weights(HIDDEN)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-2)
    np.testing.assert_allclose(lqr.gains_at(np.zeros((1, 4))),
                               HIDDEN.gains_at(np.zeros((1, 4))), rtol=1e-4, atol=1e-8)


def test_one_block_with_the_other_trusted_is_identified(hidden_logs):
    # The control cost misspecified x10 (E2E-10C's error), the state cost known.
    start = ReacherLQR(Q=HIDDEN.Q, R=tuple(10 * r for r in HIDDEN.R))
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentifiabilityWarning)
        lqr, result = calibrate_lqr(hidden_logs, start, parameters=("R",))
    assert result.converged and result.rank == 2 and not result.unidentified
    assert result.names == ("log_R[0]", "log_R[1]")
    np.testing.assert_allclose(lqr.R, HIDDEN.R, rtol=1e-2)
    assert lqr.Q == HIDDEN.Q
    assert np.all(np.isfinite(result.theta_std))


def test_bad_calls_are_refused(paper_logs):
    with pytest.raises(InputError, match="distinct blocks"):
        calibrate_lqr(paper_logs, parameters=("Q", "K"))
    with pytest.raises(InputError, match="distinct blocks"):
        calibrate_lqr(paper_logs, parameters=())
    zero_state_weight = ReacherLQR(Q=(0.0, 10.0, 1.0, 1.0))  # a valid LQR, no logarithm
    with pytest.raises(InputError, match="initial costs must be positive"):
        calibrate_lqr(paper_logs, zero_state_weight)
    with pytest.raises(InputError, match="one block"):
        calibrate_lqr(paper_logs, prior=np.zeros(6))
    with pytest.raises(InputError, match="max_windows"):
        lqr_windows(paper_logs, max_windows=0)
    short = Trajectories(**{k: v[:3] for k, v in paper_logs.as_dict().items()})
    with pytest.raises(InputError, match="windows of 5"):
        calibrate_lqr(short)
    with pytest.raises(DeclarationError, match="horizon"):
        lqr_window_policy(0)
    assert lqr_windows(paper_logs, max_windows=7)[0].shape == (7, 20)


def test_quick_calibrated_rows_invert_the_calibrated_paper_lqr(tmp_path):
    from ohio_opt.experiments import Store, run_cells
    from ohio_opt.problems.reacher.experiment import (
        CONTROLLERS,
        DOMAIN,
        PRESETS,
        ReacherDomain,
        TableConfig,
    )

    assert CONTROLLERS[0] == "given" and TableConfig().controller == "given"
    assert all(p.sizes.get("controller", "given") == "given" for name, p in PRESETS.items()
               if "calibrated" not in name)
    with pytest.raises(InputError, match="controller must be one of"):
        TableConfig(controller="known")
    with pytest.raises(InputError, match="calibration_windows"):
        TableConfig(calibration_windows=0)
    store = Store(tmp_path / "results")
    dom = ReacherDomain()
    cells = [*DOMAIN.cells("quick", rows=["E2E", "E2E-10C"], columns=["analytic"]),
             *DOMAIN.cells("quick-calibrated", rows=["E2E-10C", "E2E-10S"],
                           columns=["analytic"])]
    report = run_cells(cells, store=store, progress=False, cache=tmp_path / "cache",
                       domains={"reacher": dom})
    assert report.ok, report.summary()
    given = {r.cell.dataset: r.outcome.metrics for r in store.records("reacher", "quick")}
    calibrated = {r.cell.dataset: r.outcome.metrics
                  for r in store.records("reacher", "quick-calibrated")}
    paper = _weights(ReacherLQR())
    for row in ("E2E-10C", "E2E-10S"):
        cal = calibrated[row]["calibration"]
        assert cal["windows"] == 400 and cal["rank"] == 5 and cal["converged"]
        assert cal["start"] == {"Q": list(controller_for_row(row).Q),
                                "R": list(controller_for_row(row).R)}
        w = np.array(cal["Q"] + cal["R"])
        np.testing.assert_allclose(w / w[0], paper / paper[0], rtol=1e-2)
        # The E2E data relabelled for the calibrated controller are those of the E2E row
        # (the paper's LQR), not those of the misspecified one.
        res = calibrated[row]["relabel"]["closed_loop_residual_mean"]
        assert res == pytest.approx(given["E2E"]["relabel"]["closed_loop_residual_mean"],
                                    rel=1e-3)
    assert "calibration" not in given["E2E-10C"]
    assert given["E2E-10C"]["relabel"]["closed_loop_residual_mean"] != pytest.approx(
        given["E2E"]["relabel"]["closed_loop_residual_mean"], rel=1e-2)
