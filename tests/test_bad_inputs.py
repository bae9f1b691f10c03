"""Every bad input is refused early with an OhioError subclass and a message that helps.

One table: (name, call, error class, message fragment[, fragment that must be absent]).
Each call builds what it needs and makes one bad call; the test checks the class (an
``OhioError`` that is also a ``ValueError``), that the message contains the fragment (a
regular expression), and, where given, that it does not contain the second one.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest
from systems import double_integrator, saturated_pendulum

import ohio_opt as oo
from ohio_opt.errors import (
    DatasetError,
    DeclarationError,
    InputError,
    InverseError,
    MethodNotApplicableError,
    OhioError,
)
from ohio_opt.inverse.analytic import AnalyticSettings
from ohio_opt.inverse.implicit import DualLPSettings, KKTSettings
from ohio_opt.inverse.numerical import AdamSettings, CEMSettings, GaussNewtonSettings

# ----------------------------------------------------------------- builders


def lqr_parts():
    _, _, dyn = double_integrator()
    u = ca.SX.sym("u", 2)
    pol = oo.ExplicitPolicy(state=dyn.state, goal=u,
                            action=ca.DM([[-1.0, -1.2]]) @ (dyn.state - u))
    return pol, dyn


def lqr(**kw):
    pol, dyn = lqr_parts()
    return oo.derive_inverse(pol, dyn, **kw)


def observed(horizon=1):
    pol, _ = lqr_parts()
    return oo.derive_inverse(pol, horizon=horizon)


def with_param():
    s, u, k = ca.SX.sym("s", 1), ca.SX.sym("u", 1), ca.SX.sym("k", 1)
    return oo.derive_inverse(oo.ExplicitPolicy(state=s, goal=u, action=k * (s - u), params=k))


def pendulum(**kw):
    pol, dyn = saturated_pendulum()
    return oo.derive_inverse(pol, dyn, **kw)


def data(n=10, w=2):
    return np.random.default_rng(0).standard_normal((n, w))


def sym(name="s", n=2):
    return ca.SX.sym(name, n)


def cvxpy_policy(build):
    import cvxpy as cp

    s, g, a = cp.Parameter(2, name="s"), cp.Parameter(2, name="g"), cp.Variable(2, name="a")
    return oo.ImplicitPolicy.from_cvxpy(build(cp, a, s, g), state=s, goal=g, action=a)


def nan_gain_policy():
    s, u = sym(), sym("u")
    return oo.ExplicitPolicy(state=s, goal=u, action=ca.DM([[np.nan, -1.2]]) @ (s - u))


def nan_dynamics():
    s, a = sym(), sym("a", 1)
    return oo.Dynamics(state=s, action=a, next_state=ca.DM([[1.0, np.nan], [0.0, 1.0]]) @ s + a)


def inf_policy_sequence():
    pol, dyn = lqr_parts()
    bad = oo.ExplicitPolicy(state=dyn.state, goal=pol.goal,
                            action=ca.DM([[np.inf, -1.2]]) @ (dyn.state - pol.goal))
    return oo.derive_inverse([pol, bad], dyn, horizon=2)


def wide_action_policy():
    pol, dyn = lqr_parts()
    s, u = dyn.state, pol.goal
    return oo.derive_inverse(oo.ExplicitPolicy(state=s, goal=u, action=ca.vertcat(u - s, u[0])),
                             dyn)


def trajectories(n=10, **kw):
    fields = dict(observations=data(n), actions=data(n, 1), rewards=np.zeros(n),
                  terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool),
                  next_observations=data(n))
    fields.update(kw)
    return oo.Trajectories(**fields)


def save_into_directory(tmp):
    (tmp / "data").mkdir()
    return trajectories().save(tmp / "data")


def load_garbage(tmp):
    path = tmp / "junk.npz"
    path.write_bytes(b"not a zip file at all")
    return oo.Trajectories.load(path)


def load_corrupted(tmp):
    path = trajectories().save(tmp / "t.npz")
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    return oo.Trajectories.load(path)


def relabel_lqr(**kw):
    """Relabel ten one-episode LQR transitions with the state-only inverse."""
    traj = trajectories(n=10, terminals=np.eye(10, dtype=bool)[9])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        return oo.relabel(traj, lqr(), progress=False, **kw)


def relabel_missing_params():
    s, u, a, k = sym(), sym("u"), sym("a", 1), ca.SX.sym("k", 1)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=k * ca.DM([[-1.0, -1.2]]) @ (s - u),
                            params=k)
    dyn = oo.Dynamics(state=s, action=a, next_state=s + ca.vertcat(0, a))
    return oo.relabel(trajectories(), oo.derive_inverse(pol, dyn), progress=False)


def tmp_case(fn):
    """Mark a call that needs a temporary directory."""
    fn.needs_tmp = True
    return fn


# ----------------------------------------------------------------- the table

CASES = [
    # --- solve: states, targets, actions, init, params
    ("nan in states", lambda: lqr().solve(np.full((10, 2), np.nan), data()), InputError,
     "non-finite value.*repair"),
    ("inf in targets", lambda: lqr().solve(data(), np.full((10, 2), np.inf)), InputError,
     "targets contains 20 non-finite"),
    ("wrong target width", lambda: lqr().solve(data(), data(w=3)), InputError,
     r"width 3 .*shape \(N, 2\)"),
    ("wrong state width", lambda: lqr().solve(data(w=5), data()), InputError, "width 5"),
    ("N of states and targets differ", lambda: lqr().solve(data(), data(n=4)), InputError,
     "4 rows but the states have 10"),
    ("3-d states", lambda: lqr().solve(np.zeros((2, 2, 2)), data()), InputError, "2-D array"),
    ("scalar states", lambda: lqr().solve(1.0, data(1)), InputError, "2-D array"),
    ("missing targets", lambda: lqr().solve(data()), InputError, "targets are missing"),
    ("actions in the state case", lambda: lqr().solve(data(), data(), actions=data(w=1)),
     InputError, "not actions"),
    ("string states", lambda: lqr().solve([["a", "b"]], data(1)), InputError,
     r"states must be a real numeric array.*dtype <U1 \(strings\)"),
    ("complex states", lambda: lqr().solve(data() + 1j, data()), InputError,
     "states must be real.*complex"),
    ("complex targets", lambda: lqr().solve(data(), data() * (1 + 0j)), InputError,
     "targets must be real"),
    ("ragged states", lambda: lqr().solve([[1.0, 2.0], [3.0]], data(2)), InputError,
     "same length"),
    ("object states", lambda: lqr().solve(np.array([[object(), 1]]), data(1)), InputError,
     "Python objects"),
    ("init of wrong width", lambda: lqr().solve(data(), data(), init=data(w=3)), InputError,
     "init has width 3"),
    ("complex init", lambda: pendulum().solve(data(), data(), init=data() + 2j), InputError,
     "init must be real"),
    ("unexpected params", lambda: lqr().solve(data(), data(), params=data()), InputError,
     "no params symbols"),
    ("targets in the observed-action case", lambda: observed().solve(data(), data()),
     InputError, "observed-action case.*actions="),
    ("missing actions", lambda: observed().solve(data()), InputError, "actions are missing"),
    ("flat states with horizon 3", lambda: observed(3).solve(data(), actions=np.zeros((10, 3, 1))),
     InputError, r"\(N, 3, 2\)"),
    ("actions of the wrong window", lambda: observed(3).solve(np.zeros((10, 3, 2)),
                                                              actions=np.zeros((10, 2, 1))),
     InputError, r"actions must have shape \(N, 3, 1\)"),
    ("string actions", lambda: observed().solve(data(), actions=[["x"]] * 10), InputError,
     "actions must be a real numeric"),
    ("complex actions", lambda: observed().solve(data(), actions=data(w=1) + 1j), InputError,
     "actions must be real"),
    ("params missing", lambda: with_param().solve(data(w=1), actions=data(w=1)), InputError,
     "pass their values per transition"),
    ("params misnamed", lambda: with_param().solve(data(w=1), actions=data(w=1),
                                                   params={"kk": data(w=1)}),
     InputError, r"missing \['k'\]"),
    ("params of the wrong width", lambda: with_param().solve(data(w=1), actions=data(w=1),
                                                             params=data(w=3)),
     InputError, "params has width 3"),
    ("nan params", lambda: with_param().solve(data(w=1), actions=data(w=1),
                                              params=np.full((10, 1), np.nan)),
     InputError, "non-finite"),
    ("complex params", lambda: with_param().solve(data(w=1), actions=data(w=1),
                                                  params={"k": data(w=1) + 1j}),
     InputError, "param 'k' must be real"),
    # --- derive_inverse: horizon, method, settings
    ("horizon 0", lambda: lqr(horizon=0), InverseError, "positive integer, got 0"),
    ("horizon 2.5", lambda: lqr(horizon=2.5), InverseError, "positive integer"),
    ("horizon True", lambda: lqr(horizon=True), InverseError, "positive integer"),
    ("unknown method", lambda: lqr(method="newton"), InverseError,
     "unknown method 'newton'.*choose one of"),
    ("dual_lp on an explicit policy", lambda: lqr(method="dual_lp"), MethodNotApplicableError,
     "optimisation-based"),
    ("analytic on a nonlinear map", lambda: pendulum(method="analytic"),
     MethodNotApplicableError, "not affine in the goal.*gauss_newton"),
    ("regularised_analytic on a nonlinear map", lambda: pendulum(method="regularised_analytic"),
     MethodNotApplicableError, "not affine"),
    ("negative ridge", lambda: lqr(ridge=-1.0), InputError, "ridge must be .*>= 0"),
    ("string ridge", lambda: lqr(ridge="a lot"), InputError,
     "ridge must be a finite real number.*type str"),
    ("negative tolerance", lambda: lqr(tolerance=-1e-6), InputError,
     "tolerance must be a finite real number > 0"),
    ("nan tolerance", lambda: pendulum(tolerance=np.nan), InputError, "tolerance must be"),
    ("typo'd option", lambda: lqr(tolerence=1e-3), InputError,
     "unknown option.*'tolerence' \\(did you mean 'tolerance'\\?\\).*valid options are"),
    ("typo'd iterative option", lambda: pendulum(max_iterz=3), InputError,
     "did you mean 'max_iterations'.*damping"),
    ("option of another method", lambda: lqr(samples=10), InputError,
     "'samples'.*valid options are covariance, ridge, tolerance"),
    ("covariance of the wrong shape", lambda: lqr(covariance=np.ones((3, 3))), InputError,
     "covariance must be a finite"),
    ("covariance not positive definite", lambda: lqr(covariance=-np.eye(2)), InputError,
     "positive definite"),
    ("covariance not symmetric", lambda: lqr(covariance=np.array([[1.0, 0.5], [0.0, 1.0]])),
     InputError, "symmetric"),
    ("complex covariance", lambda: lqr(covariance=np.eye(2) * (1 + 1j)), InputError,
     "covariance must be real"),
    ("covariance checked at derive time", lambda: pendulum(covariance=np.ones(5)), InputError,
     r"covariance must be a finite \(2, 2\)"),
    ("zero max_iterations", lambda: pendulum(max_iterations=0), InputError,
     "max_iterations must be a positive integer"),
    ("fractional max_iterations", lambda: pendulum(max_iterations=2.5), InputError,
     "max_iterations must be a positive integer, got 2.5"),
    ("negative damping", lambda: pendulum(damping=-1.0), InputError, "damping must be"),
    ("unknown init", lambda: pendulum(init="random"), InputError, "init must be"),
    ("unknown fallback", lambda: pendulum(fallback="newton"), InputError,
     "fallback must be 'cem' or None"),
    ("fallback settings of the wrong type", lambda: pendulum(cem={"samples": 5}), InputError,
     "cem must be a CEMSettings"),
    ("bad nested fallback settings", lambda: pendulum(cem=CEMSettings(samples=1)), InputError,
     "samples must be an integer >= 2"),
    ("one CEM sample", lambda: pendulum(method="cem", samples=1), InputError,
     "samples must be"),
    ("elite fraction above one", lambda: pendulum(method="cem", elite_fraction=2.0),
     InputError, r"elite_fraction must be in \(0, 1\]"),
    ("zero learning rate", lambda: pendulum(method="adam", learning_rate=0.0), InputError,
     "learning_rate must be"),
    ("lower above upper", lambda: pendulum(lower=1.0, upper=-1.0), InputError,
     "lower <= upper"),
    ("bounds of the wrong width", lambda: pendulum(lower=[0.0, 0.0, 0.0]), InputError,
     "goal's width 2"),
    ("string bounds", lambda: pendulum(method="cem", upper="high"), InputError,
     "goal bound upper must be a real numeric"),
    ("two policies for horizon 3", lambda: oo.derive_inverse([lqr_parts()[0]] * 2,
                                                             lqr_parts()[1], horizon=3),
     InverseError, "2 policies were given for horizon=3"),
    ("a string as the policy", lambda: oo.derive_inverse("policy", lqr_parts()[1]),
     DeclarationError, "ExplicitPolicy"),
    ("a string as the dynamics", lambda: oo.derive_inverse(lqr_parts()[0], "dynamics"),
     InverseError, "dynamics must be"),
    ("nan in a controller gain", lambda: oo.derive_inverse(nan_gain_policy(), lqr_parts()[1]),
     DeclarationError, r"the policy \(ExplicitPolicy\) has 1 non-finite constant\(s\) \(nan\)"),
    ("nan in the dynamics", lambda: oo.derive_inverse(lqr_parts()[0], nan_dynamics()),
     DeclarationError, r"the dynamics \(Dynamics\) has 1 non-finite constant\(s\) \(nan\)"),
    ("inf gain in the second step's policy", inf_policy_sequence, DeclarationError,
     r"policy\[1\] \(ExplicitPolicy\).*\(inf\).*np.isfinite"),
    ("mismatched action widths", wide_action_policy, DeclarationError,
     "mismatched action widths"),
    # --- declarations
    ("goal is the state symbol", lambda: oo.ExplicitPolicy(state=(s := sym()), goal=s,
                                                           action=ca.sum1(s)),
     DeclarationError, "state and goal share the symbol 's_0'.*distinct, disjoint"),
    ("goal overlaps the state", lambda: oo.ExplicitPolicy(
        state=(s := sym()), goal=ca.vertcat(sym("u", 1), s[1]), action=ca.sum1(s)),
     DeclarationError, "share the symbol 's_1'"),
    ("a param is the goal", lambda: oo.ExplicitPolicy(state=sym(), goal=(u := sym("u")),
                                                      action=ca.sum1(u), params=u),
     DeclarationError, r"goal and params\[0\] share"),
    ("goal repeats a symbol", lambda: oo.ExplicitPolicy(
        state=sym(), goal=ca.vertcat((u := sym("u", 1)), u), action=u), DeclarationError,
     "goal contains the symbol 'u' twice"),
    ("dynamics action is the state", lambda: oo.Dynamics(state=(s := sym()), action=s,
                                                         next_state=2 * s),
     DeclarationError, "Dynamics: state and action share"),
    ("goal missing from the action", lambda: oo.ExplicitPolicy(state=(s := sym()),
                                                               goal=sym("u"),
                                                               action=ca.sum1(s)),
     DeclarationError, "does not depend on the goal"),
    ("state is an expression", lambda: oo.ExplicitPolicy(state=2 * sym(), goal=sym("u"),
                                                         action=sym("u")),
     DeclarationError, "pure symbols"),
    ("undeclared symbol in the action", lambda: oo.ExplicitPolicy(
        state=sym(), goal=(u := sym("u")), action=u + sym("w")), DeclarationError,
     "not declared"),
    ("Dynamics.linear of a string", lambda: oo.Dynamics.linear(A="abc", B=np.ones((2, 1))),
     DeclarationError, r"Dynamics.linear A must be a real numeric \(ns, ns\) matrix.*strings"),
    ("Dynamics.linear of complex A", lambda: oo.Dynamics.linear(np.eye(2) * 1j, np.ones((2, 1))),
     DeclarationError, "A must be real"),
    ("Dynamics.linear of nan B", lambda: oo.Dynamics.linear(np.eye(2), np.full((2, 1), np.nan)),
     DeclarationError, "A and B must be finite"),
    ("Dynamics.linear of non-square A", lambda: oo.Dynamics.linear(np.ones((2, 3)), np.ones(2)),
     DeclarationError, "A must be a square matrix"),
    ("Dynamics.linear of mismatched B", lambda: oo.Dynamics.linear(np.eye(2), np.ones((3, 1))),
     DeclarationError, "B must have 2 rows"),
    ("Dynamics.linear offset of the wrong length", lambda: oo.Dynamics.linear(
        np.eye(2), np.ones((2, 1)), c=np.ones(3)), DeclarationError, "c must be a finite vector"),
    ("Dynamics.linear of an unknown kind", lambda: oo.Dynamics.linear(np.eye(2), np.ones(2),
                                                                      kind="DX"),
     DeclarationError, "kind must be 'SX' or 'MX'"),
    ("from_ode with dt 0", lambda: oo.Dynamics.from_ode((s := sym()), sym("a", 1), -s, dt=0.0),
     DeclarationError, "dt must be a positive finite real number"),
    ("from_ode with dt nan", lambda: oo.Dynamics.from_ode((s := sym()), sym("a", 1), -s,
                                                          dt=np.float32("nan")),
     DeclarationError, "dt must be a positive finite"),
    ("from_ode with dt inf", lambda: oo.Dynamics.from_ode((s := sym()), sym("a", 1), -s,
                                                          dt=np.inf),
     DeclarationError, "dt must be a positive finite"),
    ("from_ode with dt True", lambda: oo.Dynamics.from_ode((s := sym()), sym("a", 1), -s,
                                                           dt=True),
     DeclarationError, "dt must be .*of type bool"),
    ("from_ode with dt a string", lambda: oo.Dynamics.from_ode((s := sym()), sym("a", 1), -s,
                                                               dt="0.1"),
     DeclarationError, "dt must be .*of type str"),
    ("from_ode with zero substeps", lambda: oo.Dynamics.from_ode((s := sym()), sym("a", 1), -s,
                                                                 dt=0.1, substeps=0),
     DeclarationError, "substeps must be a positive integer"),
    ("from_ode with an unknown integrator", lambda: oo.Dynamics.from_ode(
        (s := sym()), sym("a", 1), -s, dt=0.1, integrator="rk45"), DeclarationError,
     "integrator must be one of"),
    # --- datasets (datasets.py)
    ("save into a directory", tmp_case(save_into_directory), DatasetError,
     "is a directory; pass a file path inside it"),
    ("metadata as text", lambda: trajectories(metadata="text"), DatasetError,
     "metadata must be a mapping"),
    ("metadata not JSON", lambda: trajectories(metadata={"f": object()}), DatasetError,
     "JSON-serialisable"),
    ("fields of different lengths", lambda: trajectories(actions=data(5, 1)), DatasetError,
     "5 rows but observations have 10"),
    ("string observations", lambda: trajectories(observations=np.array([["a", "b"]] * 10)),
     DatasetError, "observations must be numeric"),
    ("nan observations", lambda: trajectories(observations=np.full((10, 2), np.nan)),
     DatasetError, "non-finite"),
    ("load a missing file", tmp_case(lambda tmp: oo.Trajectories.load(tmp / "none.npz")),
     DatasetError, "no dataset file"),
    ("load a file that is not a dataset", tmp_case(load_garbage), DatasetError,
     "not a readable ohio-opt dataset"),
    ("load a corrupted dataset", tmp_case(load_corrupted), DatasetError, "."),
    # --- relabel (relabel.py)
    ("goal_bounds of three entries", lambda: relabel_lqr(goal_bounds=(0, 1, 2)), InputError,
     "goal_bounds must be a pair.*of length 3"),
    ("goal_bounds low of the wrong length", lambda: relabel_lqr(goal_bounds=([0, 0, 0], 1)),
     InputError, "goal_bounds low has shape \\(3,\\).*length 2"),
    ("state_fn of the wrong width", lambda: relabel_lqr(state_fn=lambda o: o[:, :1]),
     InputError, "state_fn returned states of width 1.*shape \\(K, 2\\)"),
    ("complex goal_bounds", lambda: relabel_lqr(goal_bounds=(-1j, 1)), InputError,
     "goal_bounds low must be real"),
    ("string goal_bounds", lambda: relabel_lqr(goal_bounds=("low", 1)), InputError,
     "goal_bounds low must be a real numeric"),
    ("complex state_fn output", lambda: relabel_lqr(state_fn=lambda o: o + 0j), InputError,
     "state_fn's output must be real"),
    ("string reward_fn output", lambda: relabel_lqr(reward_fn=lambda o, a: ["r"] * len(o)),
     InputError, "reward_fn's output must be a real numeric"),
    ("params the dataset lacks", relabel_missing_params, DatasetError,
     "no field 'params'.*params_fn", r"relabel\(.*params=|pass params="),
    ("relabel horizon differs from the inverse's", lambda: relabel_lqr(horizon=2), InputError,
     "derived for horizon=1"),
    ("relabel stride 0", lambda: relabel_lqr(stride=0), InputError,
     "stride must be a positive integer"),
    ("relabel negative max_residual", lambda: relabel_lqr(max_residual=-1.0), InputError,
     "max_residual must be"),
    ("relabel of a plain dict", lambda: oo.relabel({"observations": data()}, lqr()),
     DatasetError, "must be an ohio_opt.Trajectories"),
    ("relabel with a non-inverse", lambda: oo.relabel(trajectories(), "inverse"), InputError,
     "must come from ohio_opt.derive_inverse"),
    # Settings built by hand are refused like options passed through derive_inverse.
    ("hand-built settings with a typo", lambda: GaussNewtonSettings(max_iterz=3), InputError,
     r"unknown option\(s\) 'max_iterz' \(did you mean 'max_iterations'\?\).*valid options"),
    ("hand-built KKT settings with a typo", lambda: KKTSettings(qp_solvr="casadi"),
     InputError, r"did you mean 'qp_solver'"),
    ("hand-built CEM settings with a typo", lambda: CEMSettings(sample=10), InputError,
     r"did you mean 'samples'"),
    ("hand-built settings with too many values", lambda: AnalyticSettings(None, 0.0, 1e-6, 1),
     InputError, "takes at most 3 settings"),
    ("hand-built settings given twice", lambda: AdamSettings(0.1, learning_rate=0.2),
     InputError, "'learning_rate' both by position and by name"),
    ("hand-built dual_lp settings with a string tolerance", lambda: DualLPSettings(gap_tol="x"),
     InputError, "gap_tol must be a finite real number > 0, got 'x' of type str"),
    ("dual_lp string feasibility_tol", lambda: DualLPSettings(feasibility_tol="1e-7"),
     InputError, "feasibility_tol must be a finite real number"),
    ("dual_lp zero max_alternations", lambda: DualLPSettings(max_alternations=0), InputError,
     "max_alternations must be a positive integer"),
    ("dual_lp non-bool closed_form_certificate",
     lambda: DualLPSettings(closed_form_certificate="yes"), InputError,
     "closed_form_certificate must be True or False"),
    ("dual_lp NaN goal bound", lambda: DualLPSettings(lower=[0.0, np.nan]), InputError,
     "goal bound lower must be a scalar or vector without NaN"),
    ("kkt string feasibility_tol", lambda: KKTSettings(feasibility_tol="x"), InputError,
     "feasibility_tol must be a finite real number"),
    ("kkt qp_solver as an array", lambda: KKTSettings(qp_solver=np.array([1, 2])), InputError,
     "qp_solver must be 'batched' or 'casadi'"),
    ("gauss_newton fallback as an array", lambda: GaussNewtonSettings(fallback=np.ones(2)),
     InputError, "fallback must be 'cem' or None"),
    ("nonsmooth CasADi objective of the decisions", lambda: oo.derive_inverse(
        (lambda s, u, a: oo.ImplicitPolicy(state=s, goal=u, action=a,
                                           objective=ca.sum1(ca.fabs(a - u))))(
            sym(), sym("u"), sym("a"))),
     DeclarationError, "objective applies the nonsmooth operation fabs.*t >= e and t >= -e"),
    ("cvxpy abs maximised", lambda: cvxpy_policy(lambda cp, a, s, g: cp.Problem(
        cp.Maximize(cp.sum(cp.abs(a - g))), [cp.abs(a) <= 1])), DeclarationError,
     "atom abs .*not convex in it .*problem.is_dcp\\(\\) is False"),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_refusal(case, tmp_path):
    name, call, error, fragment, *absent = case
    assert issubclass(error, OhioError)
    with pytest.raises(error, match=fragment) as info:
        call(tmp_path) if getattr(call, "needs_tmp", False) else call()
    assert isinstance(info.value, OhioError) and isinstance(info.value, ValueError)
    for bad in absent:
        assert not __import__("re").search(bad, str(info.value)), str(info.value)


def test_the_table_is_large_and_unique():
    names = [c[0] for c in CASES]
    assert len(names) >= 60 and len(set(names)) == len(names)


def test_valid_edge_values_are_accepted():
    """The refusals above are not over-eager: numpy scalars, integer arrays, inf clips."""
    s, a = sym(), sym("a", 1)
    for dt in (np.float32(0.05), np.float64(0.05), np.int64(1), 1):
        dyn = oo.Dynamics.from_ode(s, a, ca.vertcat(s[1], a[0]), dt=dt, substeps=np.int64(2))
        assert dyn.n_state == 2
    oo.Dynamics.linear(np.eye(2, dtype=int), [[0], [1]])
    u = sym("u")
    clipped = oo.ExplicitPolicy(state=s, goal=u, action=ca.fmin(ca.fmax(
        ca.DM([[-1.0, -1.2]]) @ (s - u), -np.inf), np.inf))
    inv = oo.derive_inverse(clipped, lqr_parts()[1], ridge=np.float32(0.0),
                            tolerance=np.float64(1e-6))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        res = inv.solve(np.zeros((3, 2), dtype=np.int32), np.ones((3, 2), dtype=np.float32))
    assert res.goals.shape == (3, 2)
