"""``calibrate``: shared controller parameters estimated with every transition's goal.

Held-out systems no other test uses: a saturated PD controller on a pendulum (explicit,
nonlinear), a QP tracking controller of a point mass with an unknown effort weight
(``kkt``), a two-sink, three-mode shipping LP with unknown unit costs per mode
(``dual_lp``), and a one-step LQR whose common cost scale is not identifiable.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import IdentifiabilityWarning, InputError, MethodNotApplicableError

# --- a saturated PD controller on a pendulum (explicit, nonlinear in goal and gains) ---
DT, GRAV, TORQUE_MAX, HORIZON = 0.05, 9.81, 4.0, 3
PD_TRUE = np.array([12.0, 2.5])


def pendulum_pd():
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 1), ca.SX.sym("a", 1)
    kp, kd = ca.SX.sym("kp"), ca.SX.sym("kd")
    act = TORQUE_MAX * ca.tanh((kp * (u[0] - s[0]) - kd * s[1]) / TORQUE_MAX)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=act, params=[kp, kd])
    w = s[1] + DT * (-GRAV * ca.sin(s[0]) + a[0])
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.vertcat(s[0] + DT * w, w))
    return pol, dyn, kp, kd


def pendulum_data(n, seed, theta=PD_TRUE):
    pol, dyn, _, _ = pendulum_pd()
    rng = np.random.default_rng(seed)
    S = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-2, 2, n)])
    U = S[:, :1] + rng.uniform(-0.6, 0.6, (n, 1))
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    return S, U, inv.forward(S, U, params=np.tile(theta, (n, 1)))


def test_saturated_pd_gains_recovered_on_clean_data():
    pol, dyn, kp, kd = pendulum_pd()
    S, U, ST = pendulum_data(300, 0)
    res = oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=[kp, kd],
                       initial=[8.0, 1.0], horizon=HORIZON)
    assert res.converged and res.method == "variable_projection"
    assert res.names == ("kp", "kd") and res.rank == 2 and res.unidentified == ()
    np.testing.assert_allclose(res.theta, PD_TRUE, rtol=1e-2)
    np.testing.assert_allclose(res.theta, PD_TRUE, rtol=1e-6)  # exact data: exact gains
    np.testing.assert_allclose(res.goals.goals, U, atol=1e-6)
    assert res.values == pytest.approx({"kp": 12.0, "kd": 2.5}, rel=1e-6)
    # The calibrated inverse takes no params (both were calibrated) and relabels.
    inv = res.inverse
    assert inv.param_names == () and set(inv.calibrated) == {"kp", "kd"}
    np.testing.assert_allclose(inv.solve(S, ST).goals, U, atol=1e-6)
    np.testing.assert_allclose(inv.forward(S, U), ST, atol=1e-6)
    assert np.asarray(inv.describe()["calibrated"]["kp"]) == pytest.approx(12.0, rel=1e-6)


# The QP's inner inverse without its multi-start and CEM fallback: its windows are all
# away from the acceleration bound, and the Monte Carlo stays fast.
FAST = {"multistart": "off", "fallback": None}


def _monte_carlo(run, draws):
    est, std = [], []
    for k in range(draws):
        res = run(k)
        assert res.converged, res.message
        est.append(res.theta)
        std.append(res.theta_std)
    return np.array(est), np.array(std)


def test_saturated_pd_reported_std_matches_a_monte_carlo():
    pol, dyn, kp, kd = pendulum_pd()
    S, _, ST = pendulum_data(150, 1)
    sigma, draws = 1e-3, 24
    noise = sigma * np.random.default_rng(7).standard_normal((draws, *ST.shape))

    def run(k):
        return oo.calibrate(pol, dyn, {"states": S, "targets": ST + noise[k]},
                            parameters=[kp, kd], initial=[8.0, 1.0], horizon=HORIZON)

    est, std = _monte_carlo(run, draws)
    reported = std.mean(axis=0)
    np.testing.assert_allclose(est.std(axis=0, ddof=1), reported, rtol=0.3)
    assert np.all(np.abs(est - PD_TRUE) <= 4 * std)
    # No bias beyond the Monte Carlo's own error of the mean.
    assert np.all(np.abs(est.mean(axis=0) - PD_TRUE) <= 3 * reported / np.sqrt(draws))


def test_outlier_windows_are_left_out_or_down_weighted():
    pol, dyn, kp, kd = pendulum_pd()
    S, _, ST = pendulum_data(160, 2)
    rng = np.random.default_rng(3)
    Y = ST + 1e-3 * rng.standard_normal(ST.shape)
    bad = rng.choice(160, 16, replace=False)
    Y[bad] += rng.normal(0.0, 0.3, (16, 2))  # a reset inside the window, say
    fit = {loss: oo.calibrate(pol, dyn, {"states": S, "targets": Y}, parameters=[kp, kd],
                              initial=[8.0, 1.0], horizon=HORIZON, loss=loss)
           for loss in ("linear", "huber", "cauchy")}
    clean = oo.calibrate(pol, dyn, {"states": np.delete(S, bad, 0),
                                    "targets": np.delete(Y, bad, 0)},
                         parameters=[kp, kd], initial=[8.0, 1.0], horizon=HORIZON)
    # Windows whose goal the inverse does not count as converged (a residual far above the
    # batch's noise) stay out of the fit, with any loss: weight 0.
    for loss, res in fit.items():
        assert res.converged, loss
        assert np.all(np.abs(res.theta - PD_TRUE) <= 4 * clean.theta_std), loss
        assert np.all(res.weights[~np.isin(np.arange(160), bad)] > 0), loss
    left_out = fit["linear"].weights[bad] == 0
    assert left_out.sum() >= 12
    np.testing.assert_allclose(fit["linear"].theta_std, clean.theta_std, rtol=0.2)
    assert np.median(fit["cauchy"].weights[bad]) < 0.01
    # A window at the median residual has weight 1 / (1 + 1/2^2) = 0.8 by construction.
    assert np.median(np.delete(fit["cauchy"].weights, bad)) >= 0.8 - 1e-6
    assert np.all(np.isin(fit["linear"].weights, (0.0, 1.0)))


def test_bounds_and_prior_on_theta():
    pol, dyn, kp, kd = pendulum_pd()
    S, _, ST = pendulum_data(100, 4)
    capped = oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=[kp, kd],
                          initial=[8.0, 1.0], upper=[10.0, np.inf], horizon=HORIZON)
    assert capped.theta[0] == pytest.approx(10.0)
    assert capped.theta[1] != pytest.approx(PD_TRUE[1], rel=1e-6)  # kd compensates
    # A strong prior on kd holds it; a weak one lets the data decide.
    strong = oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=[kp, kd],
                          initial=[8.0, 1.0], prior=[12.0, 2.0], prior_weight=[0.0, 1e3],
                          horizon=HORIZON)
    assert strong.theta[1] == pytest.approx(2.0, abs=1e-3)
    weak = oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=[kp, kd],
                        initial=[8.0, 1.0], prior=[12.0, 2.0], prior_weight=1e-6,
                        horizon=HORIZON)
    np.testing.assert_allclose(weak.theta, PD_TRUE, rtol=1e-3)


# --- a QP tracking controller with an unknown effort weight (kkt) ---
QP_DT, QP_HORIZON, ACCEL_MAX, RHO_TRUE = 0.1, 3, 3.0, 0.5


def point_mass_qp():
    s, u, a = ca.SX.sym("s", 4), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    rho = ca.SX.sym("rho")
    pos = s[:2] + QP_DT * s[2:] + 0.5 * QP_DT ** 2 * a
    vel = s[2:] + QP_DT * a
    obj = ca.sumsqr(pos - u) + 0.1 * ca.sumsqr(vel) + rho * QP_DT ** 2 * ca.sumsqr(a)
    pol = oo.ImplicitPolicy(state=s, goal=u, action=a, objective=obj,
                            constraints=[a <= ACCEL_MAX, a >= -ACCEL_MAX], params=[rho])
    return pol, rho


def point_mass_windows(n, seed):
    """Windows of ``QP_HORIZON`` steps (observed states and actions) under the QP."""
    pol, _ = point_mass_qp()
    step = oo.derive_inverse(pol)
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 4))
    U = x[:, :2] + rng.uniform(-0.3, 0.3, (n, 2))
    states, actions = [], []
    for _ in range(QP_HORIZON):
        a = step.forward(x, U, params=np.full((n, 1), RHO_TRUE))
        states.append(x)
        actions.append(a)
        x = np.column_stack([x[:, :2] + QP_DT * x[:, 2:] + 0.5 * QP_DT ** 2 * a,
                             x[:, 2:] + QP_DT * a])
    return np.stack(states, 1), np.stack(actions, 1), U


def test_qp_effort_weight_recovered_and_its_std_matches_a_monte_carlo():
    pol, rho = point_mass_qp()
    S, A, U = point_mass_windows(60, 5)
    clean = oo.calibrate(pol, None, {"states": S, "actions": A}, parameters=[rho],
                         initial=[0.2], horizon=QP_HORIZON)
    assert clean.goals.method == "kkt" and clean.converged
    assert clean.theta[0] == pytest.approx(RHO_TRUE, rel=1e-2)
    assert clean.theta[0] == pytest.approx(RHO_TRUE, rel=1e-6)
    np.testing.assert_allclose(clean.goals.goals, U, atol=1e-6)
    sigma = 2e-3
    draws = 20
    noise = sigma * np.random.default_rng(8).standard_normal((draws, *A.shape))

    def run(k):
        return oo.calibrate(pol, None, {"states": S, "actions": A + noise[k]},
                            parameters=[rho], initial=[0.4], horizon=QP_HORIZON,
                            options=FAST)

    est, std = _monte_carlo(run, draws)
    np.testing.assert_allclose(est.std(ddof=1), std.mean(), rtol=0.3)
    assert np.all(np.abs(est[:, 0] - RHO_TRUE) <= 4 * std[:, 0])


# --- a one-step LQR: the common cost scale is not identifiable ---


def one_step_lqr():
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    q, r = ca.SX.sym("q"), ca.SX.sym("r")
    A = ca.DM([[1.0, 0.1], [0.0, 1.0]])
    B = ca.DM([[0.005], [0.1]])
    # a = argmin q |A s + B a - u|^2 + r a^2
    act = q * B.T @ (u - A @ s) / (r + q * (B.T @ B))
    pol = oo.ExplicitPolicy(state=s, goal=u, action=act, params=[q, r])
    return pol, q, r


def test_lqr_common_scale_is_named_unidentified():
    pol, q, r = one_step_lqr()
    rng = np.random.default_rng(6)
    n = 200
    S = rng.normal(size=(n, 2))
    U = rng.normal(size=(n, 2))
    inv = oo.derive_inverse(pol)
    # One action per step and a goal of width 2: windows of three observed steps leave
    # one degree of freedom per window for the costs.
    S3 = np.stack([S, S + 0.1, S - 0.2], axis=1)
    A3 = np.stack([inv.forward(S3[:, t], U, params=np.tile([2.0, 0.01], (n, 1)))
                   for t in range(3)], axis=1)
    with pytest.warns(IdentifiabilityWarning, match=r"rank 1 < 2.*q.*r"):
        res = oo.calibrate(pol, None, {"states": S3, "actions": A3}, parameters=[q, r],
                           initial=[1.0, 0.01], horizon=3)
    assert res.rank == 1 and len(res.unidentified) == 1
    direction = res.null_space[:, 0] * np.sign(res.null_space[0, 0])
    # The free direction is the common scale: proportional to theta itself.
    np.testing.assert_allclose(direction, res.theta / np.linalg.norm(res.theta), atol=1e-6)
    assert re.fullmatch(r"[0-9.e-]+\*q \+ [0-9.e-]+\*r", res.unidentified[0])
    assert np.all(np.isinf(res.theta_std))
    # The ratio is determined: r/q is that of the data.
    assert res.theta[1] / res.theta[0] == pytest.approx(0.005, rel=1e-6)
    # Fixing the scale by a prior on q makes both finite.
    fixed = oo.calibrate(pol, None, {"states": S3, "actions": A3 + 1e-4 * rng.normal(
        size=A3.shape)}, parameters=[q, r], initial=[1.0, 0.01], horizon=3,
        prior=[2.0, 0.0], prior_weight=[10.0, 0.0])
    assert np.all(np.isfinite(fixed.theta_std)) and fixed.rank == 1
    assert fixed.theta[0] == pytest.approx(2.0, rel=1e-3)
    assert fixed.theta[1] == pytest.approx(0.01, rel=2e-2)


# --- a shipping LP with unknown unit costs per mode (dual_lp) ---
PRICE_TRUE = np.array([1.0, 0.6, 0.4])


def shipping_lp():
    """Two sinks, three modes each (truck, rail, barge); rail and barge capacities are the
    state, the demands the goal, the distances per arc and mode known params, the unit
    cost per mode and distance the unknown."""
    cap, demand = ca.SX.sym("cap", 2), ca.SX.sym("demand", 2)
    f, dist, price = ca.SX.sym("f", 6), ca.SX.sym("dist", 6), ca.SX.sym("price", 3)
    cost = ca.vertcat(*[price[m] * dist[j * 3 + m] for j in range(2) for m in range(3)])
    cons = [f >= 0, f[0] + f[1] + f[2] == demand[0], f[3] + f[4] + f[5] == demand[1],
            f[1] + f[4] <= cap[0], f[2] + f[5] <= cap[1]]
    pol = oo.ImplicitPolicy(state=cap, goal=demand, action=f, objective=ca.dot(cost, f),
                            constraints=cons, params=[dist, price])
    return pol, price


def test_lp_unit_costs_recovered_with_latent_goals():
    pol, price = shipping_lp()
    rng = np.random.default_rng(2)
    n = 300
    S, U, D = rng.uniform(0.5, 2, (n, 2)), rng.uniform(0.5, 2, (n, 2)), rng.uniform(1, 3, (n, 6))
    F = oo.derive_inverse(pol).forward(S, U, params={"dist": D,
                                                     "price": np.tile(PRICE_TRUE, (n, 1))})
    res = oo.calibrate(pol, None, {"states": S, "actions": F, "params": {"dist": D}},
                       parameters=[price], initial=[0.5, 0.75, 0.75], lower=0.0)
    assert res.method == "inverse_lp" and res.converged
    # Normalised to the sum of initial (2.0, as the truth's): the scale is not identifiable.
    assert res.theta.sum() == pytest.approx(2.0)
    assert "common scale" in res.unidentified[0] and res.rank == 2
    np.testing.assert_allclose(res.theta, PRICE_TRUE, rtol=1e-2)
    lo, hi = res.theta_range.T
    assert np.all(lo <= PRICE_TRUE + 1e-6) and np.all(PRICE_TRUE <= hi + 1e-6)
    assert np.all(lo <= res.theta) and np.all(res.theta <= hi)
    assert np.all(hi - lo < 0.02 * PRICE_TRUE)  # 300 transitions pin the costs down
    np.testing.assert_allclose(res.goals.goals, U, atol=1e-7)
    assert res.goals.converged.all()
    # Relabelling under the calibrated costs takes only the known params.
    inv = res.inverse
    assert inv.param_names == ("dist",)
    np.testing.assert_allclose(inv.solve(S, actions=F, params={"dist": D}).goals, U,
                               atol=1e-7)
    # Fewer transitions: a wider set, still holding the truth.
    few = oo.calibrate(pol, None, {"states": S[:20], "actions": F[:20],
                                   "params": {"dist": D[:20]}},
                       parameters=[price], initial=[0.5, 0.75, 0.75], lower=0.0)
    flo, fhi = few.theta_range.T
    assert np.all(fhi - flo > hi - lo)
    assert np.all(flo <= PRICE_TRUE + 1e-6) and np.all(PRICE_TRUE <= fhi + 1e-6)


def test_lp_refuses_least_squares_options():
    pol, price = shipping_lp()
    data = {"states": np.ones((3, 2)), "actions": np.ones((3, 6)),
            "params": {"dist": np.ones((3, 6))}}
    with pytest.raises(InputError, match="loss do.*not apply to an LP"):
        oo.calibrate(pol, None, data, parameters=[price], initial=[1.0, 1.0, 1.0],
                     loss="huber")


def test_lp_parameters_in_constraints_are_refused():
    s, u, f, cap = (ca.SX.sym(n, k) for n, k in (("s", 1), ("u", 1), ("f", 2), ("c", 1)))
    pol = oo.ImplicitPolicy(state=s, goal=u, action=f, objective=f[0] + 2 * f[1],
                            constraints=[f >= 0, f[0] + f[1] == u, f[0] <= cap], params=[cap])
    with pytest.raises(MethodNotApplicableError, match="cost coefficients only"):
        oo.calibrate(pol, None, {"states": np.ones((3, 1)), "actions": np.ones((3, 2))},
                     parameters=[cap], initial=[1.0])


def test_bad_arguments_say_what_to_do():
    pol, dyn, kp, kd = pendulum_pd()
    S, _, ST = pendulum_data(5, 0)
    other = ca.SX.sym("ki")
    with pytest.raises(InputError, match=r"'ki' is not a params symbol.*\['kp', 'kd'\]"):
        oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=[other],
                     initial=[1.0], horizon=HORIZON)
    with pytest.raises(InputError, match=r"initial must have shape \(2,\)"):
        oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=[kp, kd],
                     initial=[1.0, 2.0, 3.0], horizon=HORIZON)
    with pytest.raises(InputError, match="loss must be one of"):
        oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=["kp", "kd"],
                     initial={"kp": 1.0, "kd": 1.0}, horizon=HORIZON, loss="l1")
    with pytest.raises(InputError, match="params"):  # kd neither calibrated nor given
        oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=[kp],
                     initial=[1.0], horizon=HORIZON)
    # A known param given per transition, the other calibrated.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = oo.calibrate(pol, dyn, {"states": S, "targets": ST,
                                      "params": {"kd": np.full(5, 2.5)}},
                           parameters=[kp], initial=[8.0], horizon=HORIZON)
    assert res.theta[0] == pytest.approx(12.0, rel=1e-6)
    assert res.inverse.param_names == ("kd",)


def test_docs_calibration_snippet_runs():
    text = (Path(__file__).resolve().parents[2] / "docs" / "calibrate.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "oo.calibrate(" in b]
    assert len(blocks) == 1
    scope: dict = {}
    exec(compile(blocks[0], "README calibration", "exec"), scope)
    res = scope["result"]
    assert res.converged and res.rank == len(res.names)
    np.testing.assert_allclose(res.theta, scope["true_gains"], rtol=1e-2)


_CONTROLLER = '''
import casadi as ca
import ohio_opt as oo

def make():
    s, u, a = ca.SX.sym("s", 2), ca.SX.sym("u", 1), ca.SX.sym("a", 1)
    kp, kd = ca.SX.sym("kp"), ca.SX.sym("kd")
    act = 4.0 * ca.tanh((kp * (u[0] - s[0]) - kd * s[1]) / 4.0)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=act, params=[kp, kd])
    w = s[1] + 0.05 * (-9.81 * ca.sin(s[0]) + a[0])
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.vertcat(s[0] + 0.05 * w, w))
    return {"policy": pol, "dynamics": dyn, "horizon": 3, "parameters": ["kp", "kd"],
            "initial": [8.0, 1.0]}
'''


def _pendulum_trajectories(path):
    """40 episodes of 9 steps under the PD with the true gains, a new goal every 3 steps."""
    pol, dyn, _, _ = pendulum_pd()
    step = oo.derive_inverse(pol, dyn)
    rng = np.random.default_rng(9)
    episodes, length = 40, 9
    x = np.column_stack([rng.uniform(-1, 1, episodes), rng.uniform(-1, 1, episodes)])
    rows = []
    for t in range(length):
        if t % HORIZON == 0:
            goal = x[:, :1] + rng.uniform(-0.5, 0.5, (episodes, 1))
        p = np.tile(PD_TRUE, (episodes, 1))
        a = pol.evaluate(x, goal, params=p)
        nxt = step.forward(x, goal, params=p)
        rows.append((x, a, nxt, goal))
        x = nxt
    obs, act, nxt, goals = (np.stack([r[i] for r in rows], 1).reshape(episodes * length, -1)
                            for i in range(4))
    ends = np.zeros((episodes, length), bool)
    ends[:, -1] = True
    traj = oo.Trajectories(observations=obs, actions=act, rewards=np.zeros(len(obs)),
                           terminals=np.zeros(len(obs), bool), timeouts=ends.reshape(-1),
                           next_observations=nxt)
    traj.save(path)
    return traj, goals


def test_relabelling_for_the_calibrated_controller_is_one_call(tmp_path):
    pol, dyn, kp, kd = pendulum_pd()
    traj, goals = _pendulum_trajectories(tmp_path / "low.npz")
    starts = np.arange(0, len(goals), HORIZON)
    data = {"states": traj["observations"][starts],
            "targets": traj["next_observations"][starts + HORIZON - 1]}
    res = oo.calibrate(pol, dyn, data, parameters=[kp, kd], initial=[8.0, 1.0],
                       horizon=HORIZON)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentifiabilityWarning)
        high = oo.relabel(traj, res.inverse, progress=False)
    assert len(high) == len(starts)
    assert high.metadata["converged_rate"] == 1.0
    assert high.metadata["inverse"]["calibrated"]["kd"] == [[pytest.approx(2.5, rel=1e-6)]]


def test_ohio_calibrate_reads_trajectories_and_writes_json(tmp_path, monkeypatch, capsys):
    import json

    from ohio_opt.cli import main

    _pendulum_trajectories(tmp_path / "low.npz")
    (tmp_path / "ctl.py").write_text(_CONTROLLER)
    monkeypatch.chdir(tmp_path)
    code = main(["calibrate", "low.npz", "--controller", "ctl:make", "--out", "theta.json"])
    assert code == 0
    printed = capsys.readouterr().out
    assert re.search(r"kp = 12 ± [0-9.e-]+", printed) and "rank 2 of 2" in printed
    assert "120 windows of 3 steps" in printed
    saved = json.loads((tmp_path / "theta.json").read_text())
    assert saved["names"] == ["kp", "kd"] and saved["rank"] == 2
    np.testing.assert_allclose(saved["theta"], PD_TRUE, rtol=1e-6)
    assert saved["inverse"]["calibrated"]["kp"] == [[pytest.approx(12.0, rel=1e-6)]]
    # A mapping without the parameters is refused in one line (exit 2).
    (tmp_path / "bare.py").write_text(_CONTROLLER.replace(
        ', "parameters": ["kp", "kd"],\n            "initial": [8.0, 1.0]', ""))
    assert main(["calibrate", "low.npz", "--controller", "bare:make", "--out", "x.json"]) == 2
    assert "'parameters'" in capsys.readouterr().err
