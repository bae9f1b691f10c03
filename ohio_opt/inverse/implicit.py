"""Inverses of implicit controllers: the action is the solution of an LP, QP or NLP.

``"dual_lp"`` (LPs, observed-action case). The goal must enter only the constraints'
right-hand side, ``G a + H u + e(s, p) <= 0`` (or ``== 0``), with constant ``G`` and
``H``; the cost ``c(s, p)`` and ``e`` may change per transition. Recovering ``u`` so that
the observed action is optimal is the inverse LP of Chan et al. (2021), solved by
``ohio_opt.solvers.InverseLP``: the closed-form tight-constraint solution where it exists,
a general formulation otherwise, with the duality gap as the residual. Actions the LP
does not declare non-negative are split into positive and negative parts; with
``horizon > 1`` the window's LPs are stacked into one block-diagonal problem sharing the
goal.

``"kkt"`` (QPs and NLPs, both cases). The forward map (goal -> action, or goal -> state
after the horizon through the dynamics) is evaluated by batched active-set QP solves for
QPs with constant matrices (``qp_solver='batched'``, see ``KKT``), otherwise with
CasADi's own solvers inside the map: ``qrqp`` for QPs, ``sqpmethod`` over ``qrqp`` for
NLPs; the parametric sensitivities (the implicit function theorem on the active-set KKT
system) give the Jacobian, and the batched Gauss-Newton of ``numerical.py`` runs on it.
Where an active constraint saturates the action the sensitivity vanishes; such
transitions go to the CEM fallback like a clipped explicit controller, and whatever
cannot be reproduced is flagged in ``converged``. (IPOPT is not used here: through
CasADi 3.8 its solution sensitivities come back as zeros.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .._batch import BatchedFunction, ParamLayout, as_real_array
from ..errors import InputError, MethodNotApplicableError
from ..symbolic import Dynamics, ImplicitPolicy
from .base import (
    Batch,
    InverseMethod,
    InverseResult,
    MethodSettings,
    check_positive_int,
    check_real,
    lp_tight_rank,
)
from .numerical import GaussNewton, GaussNewtonSettings
from .problem import (
    ForwardMap,
    _as_dynamics_list,
    _as_policy_list,
    _check_compatible,
    _index_of,
    compose,
)

__all__ = ["derive_implicit", "DualLP", "DualLPSettings", "KKT", "KKTSettings", "solver_function"]

# Solver settings for the forward solves inside the map (quiet, tight). A failed solve
# (an infeasible QP, an SQP that does not converge) raises inside CasADi, and the batched
# evaluation turns exactly those transitions into NaN rows (flagged, never a crash).
_QRQP_OPTIONS: dict[str, Any] = {"print_iter": False, "print_header": False,
                                 "print_info": False, "error_on_fail": True}
_SQP_OPTIONS: dict[str, Any] = {
    "qpsol": "qrqp",
    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                      "error_on_fail": False},
    "print_time": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": True,
    "tol_pr": 1e-12,
    "tol_du": 1e-12,
    "max_iter": 200,
}
def _flat_params(policy: ImplicitPolicy) -> tuple[list[Any], list[Any]]:
    """Pure-symbol vectors standing for each param, and the expressions they replace."""
    flats, originals = [], []
    for i, q in enumerate(policy.params):
        if q.shape[1] == 1:
            flats.append(q)
        else:
            flats.append(type(q).sym(f"_p{i}", q.numel()))
        originals.append(q)
    return flats, originals


def solver_function(policy: ImplicitPolicy) -> ca.Function:
    """``(s, u, *params) -> a``: the controller's optimisation problem as a CasADi function.

    The problem is solved over the full decision vector ``(action, *auxiliaries)`` (an
    MPC's plan and predicted states) and only the applied action is returned. QPs use
    ``qrqp``, NLPs ``sqpmethod``, both through CasADi, so that the function can be
    differentiated (parametric sensitivities). LPs are not built here: their inverse
    and forward solves work on the LP's matrices through ``ohio_opt.solvers``.
    """
    flats, originals = _flat_params(policy)
    subst_from = [q for q, f in zip(originals, flats, strict=True) if q is not f]
    subst_to = [ca.reshape(f, q.shape) for q, f in zip(originals, flats, strict=True)
                if q is not f]
    f = policy.objective
    g = policy.constraint_expr
    if subst_from:
        f = ca.substitute([f], subst_from, subst_to)[0]
        g = ca.substitute([g], subst_from, subst_to)[0]
    p = ca.vertcat(policy.state, policy.goal, *flats)
    problem = {"x": policy.decision, "p": p, "f": f, "g": g}
    cls = policy.problem_class
    if cls == "lp":
        raise MethodNotApplicableError(
            "LP controllers are inverted with method='dual_lp' on their matrices; no "
            "differentiable solver is built for them."
        )
    if cls == "qp":
        solver = ca.qpsol("action_qp", "qrqp", problem, _QRQP_OPTIONS)
    else:
        solver = ca.nlpsol("action_nlp", "sqpmethod", problem, _SQP_OPTIONS)
    lbg, ubg = policy.constraint_bounds
    s_mx = ca.MX.sym("s", policy.n_state)
    u_mx = ca.MX.sym("u", policy.n_goal)
    p_mx = [ca.MX.sym(f"param{i}", *q.shape) for i, q in enumerate(originals)]
    sol = solver(
        x0=ca.DM.zeros(policy.n_decision),
        p=ca.vertcat(s_mx, u_mx, *[ca.vec(q) for q in p_mx]),
        lbg=ca.DM(lbg),
        ubg=ca.DM(ubg),
    )
    action = sol["x"][: policy.n_action]
    return ca.Function("implicit_policy", [s_mx, u_mx, *p_mx], [action])


# --------------------------------------------------------------------------- dual LP


@dataclass(frozen=True)
class DualLPSettings(MethodSettings):
    """Settings of the inverse-LP method."""

    feasibility_tol: float = 1e-7
    """Largest constraint violation of the observed action still counted as feasible."""
    gap_tol: float = 1e-6
    """Duality gap, relative to ``1 + |c^T a|``, below which the action counts as optimal."""
    lower: Any = None
    """Lower bounds on the goal (force the general formulation where the tight one breaks
    them)."""
    upper: Any = None
    """Upper bounds on the goal."""
    max_alternations: int = 20
    """Iterations of the general (alternating-LP) formulation."""
    closed_form_certificate: bool = True
    """Certify optimality in closed form, grouped by complementary-slackness pattern,
    before any LP; ``False`` solves one HiGHS LP per transition (the reference path)."""
    block_size: int = 256
    """Transitions stacked into one block-diagonal HiGHS model where an LP is needed."""

    def validate(self) -> None:
        check_real(self.feasibility_tol, "feasibility_tol", minimum=0.0)
        check_real(self.gap_tol, "gap_tol", minimum=0.0)
        check_positive_int(self.max_alternations, "max_alternations")
        check_positive_int(self.block_size, "block_size")
        if not isinstance(self.closed_form_certificate, bool | np.bool_):
            raise InputError(
                f"closed_form_certificate must be True or False, got "
                f"{self.closed_form_certificate!r}."
            )
        for name in ("lower", "upper"):
            value = getattr(self, name)
            if value is not None:
                bound = as_real_array(value, f"goal bound {name}",
                                      expected="scalar or vector")
                if bound.ndim > 1 or np.any(np.isnan(bound)):
                    raise InputError(
                        f"goal bound {name} must be a scalar or vector without NaN, got "
                        f"{value!r}."
                    )


@dataclass(frozen=True)
class _LPData:
    """``G a + H u + e(s, p)`` rows and cost ``c(s, p)`` of one step's LP (sparse)."""

    G: sp.csr_matrix
    H: sp.csr_matrix
    is_eq: np.ndarray
    nonneg: np.ndarray
    keep_rows: np.ndarray
    c_and_e: BatchedFunction


def _to_csr(m: Any) -> sp.csr_matrix:
    dm = ca.DM(m)
    colind, row = dm.sparsity().get_ccs()
    return sp.csc_matrix((np.asarray(dm.nonzeros(), dtype=float), row, colind),
                         shape=dm.shape).tocsr()


def _lp_data(policy: ImplicitPolicy) -> _LPData:
    """Read the LP's matrices off the declaration; refuse what the inverse LP cannot take.

    The columns are the full decision vector ``(action, *auxiliaries)``.
    """
    a, u = policy.decision, policy.goal
    g = policy.constraint_expr
    lo, hi = policy.constraint_bounds
    c = ca.gradient(policy.objective, a)
    if ca.depends_on(c, u):
        raise MethodNotApplicableError(
            "method='dual_lp' needs the goal in the constraints' right-hand side only, but "
            "the LP's cost depends on the goal; use method='kkt' on a QP formulation."
        )
    G = ca.jacobian(g, a)
    H = ca.jacobian(g, u)
    known = ca.vertcat(policy.state, *[ca.vec(q) for q in policy.params])
    inputs = ca.vertcat(known, u)
    for name, M in (("constraint matrix in the action", G), ("goal matrix", H)):
        if ca.depends_on(M, inputs):
            raise MethodNotApplicableError(
                f"method='dual_lp' needs a constant {name} (the inverse LP shares its "
                f"structure over the dataset), but it depends on the state, goal or params; "
                f"write those terms into the right-hand side or use method='kkt'."
            )
    e = ca.substitute(
        ca.substitute(g, a, ca.DM.zeros(policy.n_decision)), u, ca.DM.zeros(policy.n_goal)
    )
    G_, H_ = (_to_csr(m) for m in ca.Function("lp_const", [], [G, H]).call([]))
    is_eq = lo == hi
    # Rows "-a_j <= 0" are the non-negativity the inverse LP assumes: drop them and mark a_j.
    rows_known, _ = ca.jacobian_sparsity(e, known).get_triplet() if known.numel() else ([], [])
    e_fixed = np.ones(G_.shape[0], dtype=bool)
    e_fixed[np.asarray(rows_known, dtype=int)] = False
    e_at_zero = ca.Function("e0", [policy.state, *policy.params], [e])
    zeros = [ca.DM.zeros(*x.shape) for x in (policy.state, *policy.params)]
    e_val = np.asarray(e_at_zero.call(zeros)[0].full()).reshape(-1)
    single = np.diff(G_.indptr) == 1
    first = G_.indices[np.minimum(G_.indptr[:-1], max(G_.nnz - 1, 0))]
    value = G_.data[np.minimum(G_.indptr[:-1], max(G_.nnz - 1, 0))] if G_.nnz else np.zeros(0)
    bound_row = (
        single & (value < 0) & (np.diff(H_.indptr) == 0) & ~is_eq & e_fixed & (e_val == 0)
    )
    nonneg = np.zeros(policy.n_decision, dtype=bool)
    nonneg[first[bound_row]] = True
    fn = ca.Function("lp_vectors", [policy.state, *policy.params], [c, e])
    return _LPData(G_, H_, is_eq, nonneg, ~bound_row, BatchedFunction(fn))


def _check_bounded(policy: ImplicitPolicy, d: _LPData) -> None:
    """Refuse an LP whose constant cost is unbounded below for every goal.

    The goal moves only the right-hand side, so the recession cone ``{G d <= 0, d_j >= 0
    where declared}`` is the same for every goal: if the cost decreases along it, no goal
    has an optimal action. A cost that depends on the state or params is checked per
    transition instead (``residual = inf``).
    """
    from ohio_opt.solvers import LinearProgram, Status

    c = ca.gradient(policy.objective, policy.decision)
    known = ca.vertcat(policy.state, *[ca.vec(q) for q in policy.params])
    if known.numel() and ca.depends_on(c, known):
        return
    c_val = np.asarray(ca.Function("c", [], [c]).call([])[0].full(), dtype=float).reshape(-1)
    G, eq = d.G[d.keep_rows], d.is_eq[d.keep_rows]
    cone = LinearProgram(
        c=c_val,
        A_ub=G[~eq] if (~eq).any() else None,
        b_ub=np.zeros(int((~eq).sum())) if (~eq).any() else None,
        A_eq=G[eq] if eq.any() else None,
        b_eq=np.zeros(int(eq.sum())) if eq.any() else None,
        lb=np.where(d.nonneg, 0.0, -1.0),
        ub=1.0,
    )
    r = cone.solve()
    if r.status is Status.OPTIMAL and r.objective < -1e-9 * (1 + np.abs(c_val).max()):
        raise MethodNotApplicableError(
            "method='dual_lp': the LP is unbounded below for every goal (the cost decreases "
            f"along the direction {np.round(r.x, 6).tolist()} of the action, which no "
            "constraint limits), so no observed action can be optimal; bound the action "
            "(add the missing constraints) or change the cost."
        )


class DualLP(InverseMethod):
    """Inverse LP: goals that make the observed actions optimal (observed-action case).

    ``residual`` is ``violation + gap / (1 + |c^T a|)``: the largest violation of the
    LP's constraints by the observed action under the recovered goal plus the relative
    duality gap, so it is 0 exactly when the action is optimal for the goal and grows
    with how far it is from being reproducible (an action that breaks a constraint the
    goal does not move keeps its violation for every goal). ``inf`` means that the LP is
    unbounded below under the transition's cost, so no goal makes any action optimal. An
    LP whose constant cost is unbounded for every goal is refused when the inverse is
    derived. The closed forms (tight goal, grouped dual certificates) are vectorised over
    the batch; degenerate or non-optimal transitions are certified by block-diagonal
    HiGHS LPs.
    """

    name = "dual_lp"
    Settings = DualLPSettings

    @classmethod
    def applies_to(cls, fmap: Any) -> str | None:
        return None

    def __init__(self, fmap: ForwardMap, settings: DualLPSettings, policies: list[Any]) -> None:
        super().__init__(fmap, settings)
        from ohio_opt.solvers import InverseLP, InverseLPSettings

        datas = []
        cache: dict[int, _LPData] = {}
        for p in policies:
            if id(p) not in cache:
                cache[id(p)] = _lp_data(p)
                _check_bounded(p, cache[id(p)])
            datas.append(cache[id(p)])
        self._steps = datas
        self._params = [list(p.params) for p in policies]
        self._forward_lps: dict[int, Any] = {}
        blocks_ub, blocks_eq, bu, be = [], [], [], []
        for d in datas:
            G, H = d.G[d.keep_rows], d.H[d.keep_rows]
            eq = d.is_eq[d.keep_rows]
            # Split free actions a = a+ - a- so every variable is non-negative.
            free = ~d.nonneg
            Gx = sp.hstack([G, -G[:, free]], format="csr")
            blocks_ub.append(Gx[~eq])
            blocks_eq.append(Gx[eq])
            bu.append(-H[~eq])
            be.append(-H[eq])
        self._A_ub = sp.block_diag(blocks_ub, format="csr")
        self._A_eq = sp.block_diag(blocks_eq, format="csr")
        self._B_ub = sp.vstack(bu, format="csr")
        self._B_eq = sp.vstack(be, format="csr")
        self._inverse = InverseLP(
            A_ub=self._A_ub,
            B_ub=self._B_ub,
            A_eq=self._A_eq if self._A_eq.shape[0] else None,
            B_eq=self._B_eq if self._A_eq.shape[0] else None,
            u_lower=settings.lower,
            u_upper=settings.upper,
            settings=InverseLPSettings(
                feasibility_tol=settings.feasibility_tol,
                gap_tol=settings.gap_tol,
                max_alternations=settings.max_alternations,
                closed_form_certificate=settings.closed_form_certificate,
                block_size=settings.block_size,
            ),
        )

    def forward(self, z: np.ndarray, u: np.ndarray, p: list[np.ndarray]) -> np.ndarray:
        """The LPs' solutions ``(N, horizon * na)`` under goals ``u`` (HiGHS via solvers).

        Infeasible or unbounded instances give NaN rows.
        """
        from ohio_opt.solvers import LinearProgram

        fm = self.fmap
        ns = fm.n_state
        out = []
        for t, d in enumerate(self._steps):
            if id(d) not in self._forward_lps:
                G, eq = d.G[d.keep_rows], d.is_eq[d.keep_rows]
                self._forward_lps[id(d)] = LinearProgram(
                    c=np.zeros(fm.n_action),
                    A_ub=G[~eq] if (~eq).any() else None,
                    b_ub=np.zeros(int((~eq).sum())) if (~eq).any() else None,
                    A_eq=G[eq] if eq.any() else None,
                    b_eq=np.zeros(int(eq.sum())) if eq.any() else None,
                    lb=np.where(d.nonneg, 0.0, -np.inf),
                )
            lp = self._forward_lps[id(d)]
            p_t = [p[_index_of(q, fm.layout.symbols)] for q in self._params[t]]
            c, e = d.c_and_e(z[t * ns : (t + 1) * ns], *p_t)
            rhs = -(e.T[:, d.keep_rows] + u @ d.H[d.keep_rows].T)
            eq = d.is_eq[d.keep_rows]
            res = lp.solve_many(
                c=c.T,
                b_ub=rhs[:, ~eq] if (~eq).any() else None,
                b_eq=rhs[:, eq] if eq.any() else None,
            )
            out.append(np.where(res.ok[:, None], res.x, np.nan))
        return np.hstack(out)

    def solve(self, batch: Batch) -> InverseResult:
        fm = self.fmap
        ns, na = fm.n_state, fm.n_action
        xs, cs, b_ub, b_eq = [], [], [], []
        layout_syms = fm.layout.symbols
        for t, d in enumerate(self._steps):
            z_t = batch.z[t * ns : (t + 1) * ns]
            p_t = [batch.p[_index_of(q, layout_syms)] for q in self._params[t]]
            c, e = d.c_and_e(z_t, *p_t)
            c, e = c.T, e.T
            a = batch.y[t * na : (t + 1) * na].T
            free = ~d.nonneg
            xs.append(np.hstack([np.where(d.nonneg, a, np.maximum(a, 0)),
                                 np.maximum(-a[:, free], 0)]))
            cs.append(np.hstack([c, -c[:, free]]))
            e = e[:, d.keep_rows]
            eq = d.is_eq[d.keep_rows]
            b_ub.append(-e[:, ~eq])
            b_eq.append(-e[:, eq])
        X = np.hstack(xs)
        b0_ub = np.hstack(b_ub)
        res = self._inverse.solve(
            X,
            c=np.hstack(cs),
            b0_ub=b0_ub,
            b0_eq=np.hstack(b_eq) if self._A_eq.shape[0] else None,
        )
        # Negative observed actions declared non-negative break x >= 0 for every goal:
        # InverseLP counts them in the violation, so the residual measures them.
        return InverseResult(
            goals=res.u,
            residual=res.residual,
            converged=res.converged,
            iterations=np.zeros(batch.n, dtype=int),
            method=self.name,
            fallback_used=np.zeros(batch.n, dtype=bool),
            rank=lp_tight_rank(self._A_ub, self._B_ub, self._B_eq, X, b0_ub, res.u,
                               self.settings.feasibility_tol),
        )


# --------------------------------------------------------------------------- KKT


@dataclass(frozen=True)
class KKTSettings(GaussNewtonSettings):
    """Settings of the KKT inverse: Gauss-Newton's, plus the forward solver."""

    qp_solver: str = "batched"
    """'batched': QP controllers are solved for the whole batch at once by
    ``ohio_opt.solvers.solve_qp_batch`` (active set, one KKT inverse per distinct active
    set) with vectorised sensitivities; 'casadi': one CasADi ``qrqp`` call per transition
    (the reference path). NLP controllers always use CasADi."""
    feasibility_tol: float = 1e-7
    """Largest violation of the controller's constraints by an observed action (at the
    recovered goal) still counted as feasible."""

    def validate(self) -> None:
        super().validate()
        if not (isinstance(self.qp_solver, str) and self.qp_solver in ("batched", "casadi")):
            raise InputError(f"qp_solver must be 'batched' or 'casadi', got {self.qp_solver!r}.")
        check_real(self.feasibility_tol, "feasibility_tol", minimum=0.0)


class _Affine:
    """``expr(w, p)`` evaluated batched: numpy ``M w + c`` when it is affine in ``w`` with
    constant coefficients and free of params, else a batched CasADi function."""

    def __init__(self, exprs: list[Any], w: Any, params: list[Any], name: str) -> None:
        out = ca.vertcat(*[ca.vec(e) for e in exprs])
        self.sizes = [int(e.numel()) for e in exprs]
        pv = ca.vertcat(*[ca.vec(q) for q in params]) if params else None
        M = ca.jacobian(out, w)
        const = bool(ca.is_linear(out, w)) and not ca.depends_on(M, w) and (
            pv is None or not ca.depends_on(out, pv))
        self.const = const
        if const:
            c0 = ca.substitute(out, w, ca.DM.zeros(w.numel()))
            M_, c_ = ca.Function(name, [], [M, c0]).call([])
            self.M = np.asarray(M_.full(), dtype=float)
            self.c = np.asarray(c_.full(), dtype=float).reshape(-1)
        else:
            f = ca.Function(name, [w, *params], [out])
            if isinstance(w, ca.MX):
                try:
                    f = f.expand()
                except RuntimeError:
                    pass
            self.fn = BatchedFunction(f)

    def __call__(self, W: np.ndarray, P: list[np.ndarray]) -> list[np.ndarray]:
        """``W`` is ``(N, nw)``; returns one ``(N, size)`` block per expression."""
        if self.const:
            full = W @ self.M.T + self.c
        else:
            (full,) = self.fn(W.T, *P)
            full = full.T
        return np.split(full, np.cumsum(self.sizes)[:-1], axis=1)


def _pure(exprs: list[Any], groups: list[Any], name: str) -> tuple[Any, list[Any]]:
    """One pure symbol standing for the stacked ``groups`` (MX needs one to differentiate
    with respect to), and ``exprs`` rewritten in it."""
    kind = type(groups[0])
    sizes = [int(g.numel()) for g in groups]
    w = kind.sym(name, sum(sizes))
    parts, start = [], 0
    for g, k in zip(groups, sizes, strict=True):
        parts.append(ca.reshape(w[start : start + k], g.shape))
        start += k
    return w, list(ca.substitute(list(exprs), list(groups), parts))


class _QPStep:
    """One step's QP ``min 1/2 x^T P x + q^T x, lbg <= C x + e <= ubg`` over the decision
    vector ``x = (a, aux)``, with the data and sensitivities as batched functions of
    ``w = (s, u)`` (and the step's params)."""

    def __init__(self, policy: ImplicitPolicy) -> None:
        decision = [policy.action, *getattr(policy, "auxiliaries", ())]
        self.na = policy.n_action
        params = list(policy.params)
        f, g = policy.objective, policy.constraint_expr
        x, (f, g) = _pure([f, g], decision, "x")
        w, (f, g) = _pure([f, g], [policy.state, policy.goal], "w")
        self.n = int(x.numel())
        self.nw = int(w.numel())
        lbg, ubg = policy.constraint_bounds
        self.lbg, self.ubg = np.asarray(lbg, float), np.asarray(ubg, float)
        self.m = int(g.numel())
        x0 = ca.DM.zeros(self.n)
        grad = ca.gradient(f, x)
        Pm = ca.hessian(f, x)[0]
        Cm = ca.jacobian(g, x) if self.m else ca.DM.zeros(0, self.n)
        q = ca.substitute(grad, x, x0)
        e = ca.substitute(g, x, x0) if self.m else ca.DM.zeros(0, 1)
        inputs = ca.vertcat(w, *[ca.vec(q_) for q_ in params])
        if ca.depends_on(ca.vertcat(ca.vec(Pm), ca.vec(Cm)), inputs):
            raise MethodNotApplicableError(
                "qp_solver='batched' needs the QP's Hessian and constraint matrix to be "
                "constant; use qp_solver='casadi' for this controller."
            )
        P_, C_ = ca.Function("qp_mats", [], [ca.densify(Pm), ca.densify(Cm)]).call([])
        self.P = np.asarray(P_.full(), dtype=float).reshape(self.n, self.n)
        self.C = np.asarray(C_.full(), dtype=float).reshape(self.m, self.n)
        self.q_e = _Affine([q, e], w, params, "qp_vectors")
        # At fixed (x, z) the KKT residual's derivative in w: d grad_x L/dw, d g/dw.
        self.Lw_gw = _Affine([ca.jacobian(q, w), ca.jacobian(e, w)], w, params, "qp_dw")
        self.params = params
        # Data affine in w with constant coefficients (the usual MPC): the derivatives are
        # the same for every transition, and the Jacobian is one matrix per active set.
        self.shared_dw: tuple[np.ndarray, np.ndarray] | None = None
        if self.Lw_gw.const and not np.any(self.Lw_gw.M):
            Lw, gw = np.split(self.Lw_gw.c, [self.n * self.nw])
            self.shared_dw = (Lw.reshape(self.nw, self.n).T.copy(),
                              gw.reshape(self.nw, self.m).T.copy())
        from ohio_opt.solvers.batch_qp import KKTInverseCache

        # The KKT inverses depend on the active set only: kept over the whole inverse.
        self.cache = KKTInverseCache(self.P, self.C)

    def solve(self, W: np.ndarray, P: list[np.ndarray], jacobian: bool,
              active: np.ndarray | None = None, cols: slice = slice(None)
              ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Decision vectors ``(N, n)``, if asked ``dx/dw[..., cols]`` ``(N, n, k)``, and
        the final active sets (``active``: a starting guess for them)."""
        from ohio_opt.solvers.batch_qp import active_set_jacobian, solve_qp_batch

        N = W.shape[0]
        q, e = self.q_e(W, P)
        res = solve_qp_batch(self.P, q, self.C, self.lbg - e, self.ubg - e, active=active,
                             cache=self.cache)
        if not jacobian:
            return res.x, None, res.active
        if self.shared_dw is not None:
            Lw, gw = self.shared_dw
            return res.x, active_set_jacobian(res, Lw[:, cols], gw[:, cols]), res.active
        Lw, gw = self.Lw_gw(W, P)
        Lw = Lw.reshape(N, self.nw, self.n).transpose(0, 2, 1)[:, :, cols]
        gw = gw.reshape(N, self.nw, self.m).transpose(0, 2, 1)[:, :, cols]
        return res.x, active_set_jacobian(res, Lw, gw), res.active


class _WarmStart:
    """Each transition's last active set at one step, found again by a hash of the
    transition's inputs, as the starting guess of its next solve (the Gauss-Newton
    iterations move the goal little). Only a guess: the active-set iteration checks it,
    so a collision or a stale entry costs iterations, never accuracy."""

    def __init__(self) -> None:
        self.keys: np.ndarray | None = None
        self.act: np.ndarray | None = None

    def get(self, h: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(active sets or None, positions of the hits or None)``."""
        if self.keys is None or self.act is None or self.keys.size == 0:
            return None, None
        pos = np.minimum(np.searchsorted(self.keys, h), self.keys.size - 1)
        hit = self.keys[pos] == h
        if not hit.all():
            return (np.where(hit[:, None], self.act[pos], 0).astype(np.int8) if hit.any()
                    else None), None
        return self.act[pos], pos

    def put(self, h: np.ndarray, act: np.ndarray, pos: np.ndarray | None) -> None:
        if pos is not None and self.act is not None:
            self.act[pos] = act  # the same transitions (or a subset): update in place
        else:
            order = np.argsort(h, kind="stable")
            self.keys, self.act = h[order], act[order]


class _BatchedQPMap:
    """The forward map of QP controllers evaluated with batched QP solves.

    Stands in for the CasADi ``ForwardMap`` (same ``value`` / ``value_and_jacobian``
    layouts, every other attribute delegated), so that Gauss-Newton runs unchanged on it.
    Observed-action case: ``y`` stacks each step's action at its observed state. State
    case: the actions drive the dynamics, and the Jacobian chains through them.
    """

    def __init__(self, fmap: ForwardMap, pols: list[ImplicitPolicy],
                 dyns: list[Dynamics] | None) -> None:
        self._fmap = fmap
        cache: dict[int, _QPStep] = {}
        self._steps = []
        for p in pols:
            if id(p) not in cache:
                cache[id(p)] = _QPStep(p)
            self._steps.append(cache[id(p)])
        self._pol_params = [list(p.params) for p in pols]
        self._warm = [_WarmStart() for _ in pols]
        self._hash_vector = np.zeros(0)
        self._dyns = None
        if dyns is not None:
            dcache: dict[int, Any] = {}
            self._dyns = []
            self._dyn_params = [list(d.params) for d in dyns]
            for d in dyns:
                if id(d) not in dcache:
                    sa, (nxt,) = _pure([d.next_state], [d.state, d.action], "sa")
                    dcache[id(d)] = _Affine([nxt, ca.jacobian(nxt, sa)], sa, list(d.params),
                                            "dyn")
                self._dyns.append(dcache[id(d)])

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fmap, name)

    def constraint_rows(self, t: int, S: np.ndarray, U: np.ndarray, A: np.ndarray,
                        p_t: list[np.ndarray]) -> np.ndarray:
        """Step ``t``'s constraint rows ``C a + e(s, u)`` ``(m, N)`` at given actions (a
        controller without auxiliaries); columns are transitions."""
        st = self._steps[t]
        _, e = st.q_e(np.hstack([S.T, U.T]), p_t)
        return (A.T @ st.C.T + e).T

    def _p(self, own: list[Any], p: tuple[np.ndarray, ...]) -> list[np.ndarray]:
        syms = self._fmap.layout.symbols
        return [p[_index_of(q, syms)] for q in own]

    def _row_keys(self, z: np.ndarray, p: tuple[np.ndarray, ...]) -> np.ndarray:
        """A hash of each transition's inputs (the map's ``z`` and its params)."""
        N = z.shape[1]
        if N == 0:
            return np.zeros(0)
        # A param block is (rows, N * cols): each transition's own columns.
        parts = [z, *(np.asarray(q, dtype=float).reshape(q.shape[0], N, -1)
                      .transpose(0, 2, 1).reshape(-1, N) for q in p)]
        rows = np.concatenate(parts, axis=0) if len(parts) > 1 else z
        if self._hash_vector.size != rows.shape[0]:
            self._hash_vector = np.random.default_rng(7).standard_normal(size=(rows.shape[0],))
        return np.asarray(self._hash_vector @ rows)

    def _solve_step(self, t: int, keys: np.ndarray, W: np.ndarray, p: tuple[np.ndarray, ...],
                    jac: bool, cols: slice) -> tuple[np.ndarray, np.ndarray | None]:
        st = self._steps[t]
        start, pos = self._warm[t].get(keys)
        x, dx, act = st.solve(W, self._p(self._pol_params[t], p), jac, start, cols)
        self._warm[t].put(keys, act, pos)
        return x, dx

    def _run(self, z: np.ndarray, uT: np.ndarray, p: tuple[np.ndarray, ...], jac: bool
             ) -> tuple[np.ndarray, np.ndarray | None]:
        fm = self._fmap
        U = uT.T
        N, nu = U.shape
        ns, na = fm.n_state, fm.n_action
        keys = self._row_keys(np.asarray(z, dtype=float), p)
        if self._dyns is None:
            ys, Js = [], []
            for t in range(len(self._steps)):
                S = z[t * ns : (t + 1) * ns].T
                # Only the goal's columns: the observed states are fixed.
                x, dx = self._solve_step(t, keys, np.hstack([S, U]), p, jac, slice(ns, None))
                ys.append(x[:, :na])
                if jac and dx is not None:
                    Js.append(dx[:, :na])
            if len(ys) == 1:
                return ys[0], (Js[0] if jac else None)
            return np.hstack(ys), (np.concatenate(Js, axis=1) if jac else None)
        S = z.T
        dS = np.zeros((N, ns, nu))
        for t, dyn in enumerate(self._dyns):
            x, dx = self._solve_step(t, keys, np.hstack([S, U]), p, jac, slice(None))
            A = x[:, :na]
            nxt, Jd = dyn(np.hstack([S, A]), self._p(self._dyn_params[t], p))
            if jac and dx is not None:
                Jd = Jd.reshape(N, ns + na, ns).transpose(0, 2, 1)
                da_ds, da_du = dx[:, :na, :ns], dx[:, :na, ns:]
                dA = da_ds @ dS + da_du
                dS = Jd[:, :, :ns] @ dS + Jd[:, :, ns:] @ dA
            S = nxt
        return S, (dS if jac else None)

    def value(self, z: np.ndarray, uT: np.ndarray, *p: np.ndarray) -> list[np.ndarray]:
        y, _ = self._run(z, uT, p, False)
        return [y.T]

    def value_and_jacobian(self, z: np.ndarray, uT: np.ndarray, *p: np.ndarray
                           ) -> list[np.ndarray]:
        y, J = self._run(z, uT, p, True)
        assert J is not None
        N, ny, nu = J.shape
        return [y.T, J.transpose(1, 0, 2).reshape(ny, N * nu)]


class KKT(GaussNewton):
    """Gauss-Newton through the KKT sensitivities of a QP/NLP controller.

    QP controllers (constant Hessian and constraint matrix in the decision variables)
    are solved for the whole batch at once by default (``qp_solver='batched'``):
    ``ohio_opt.solvers.batch_qp.solve_qp_batch`` runs an active-set iteration on every
    transition together, each started from the active set its previous Gauss-Newton
    evaluation ended with, sharing one KKT inverse between the transitions with the same
    active rows; the inverses are kept for the whole inverse (they depend on the active
    rows only), and the sensitivities reuse them (``active_set_jacobian``; with data
    affine in the state and goal, one Jacobian per active set), so one Gauss-Newton
    iteration costs a few matrix products per distinct active set.
    ``qp_solver='casadi'``, and every NLP, calls CasADi (``qrqp`` / ``sqpmethod``) per
    transition. In the observed-action case an observed action that violates the
    controller's constraints at the recovered goal is never reproducible: its violation
    is added to the residual and it is not converged. Transitions whose forward solve
    fails (an infeasible QP, an SQP that finds no solution) get NaN forward values, on
    both paths: they end unconverged (``residual = inf`` where the solve fails at the
    final goal), and the other transitions of the batch are unaffected.
    """

    name = "kkt"
    Settings = KKTSettings

    @classmethod
    def applies_to(cls, fmap: Any) -> str | None:
        if not getattr(fmap, "implicit", False):
            return "method='kkt' inverts optimisation-based controllers (ImplicitPolicy)"
        return None

    def __init__(self, fmap: ForwardMap, settings: KKTSettings,
                 pols: list[ImplicitPolicy] | None = None,
                 dyns: list[Dynamics] | None = None) -> None:
        super().__init__(fmap, settings)
        self._casadi_map = fmap
        self._pols = pols or []
        all_qp = bool(self._pols) and all(p.problem_class == "qp" for p in self._pols)
        if settings.qp_solver == "batched" and all_qp:
            try:
                self.fmap = _BatchedQPMap(fmap, self._pols, dyns)
            except MethodNotApplicableError:
                pass  # matrices that move with the state or goal: CasADi per transition
        self._violation: list[Any] = []
        cache: dict[int, Any] = {}
        for p in self._pols:
            if id(p) not in cache and p.auxiliaries:
                cache[id(p)] = None  # rows in unobserved auxiliaries: not checked
            elif id(p) not in cache:
                g = p.constraint_expr
                cache[id(p)] = BatchedFunction(ca.Function(
                    "constraint_rows", [p.state, p.goal, p.action, *p.params], [g]))
            self._violation.append(cache[id(p)])

    def forward(self, z: np.ndarray, u: np.ndarray, p: list[np.ndarray]) -> np.ndarray:
        """What the controllers produce under goals ``u`` ``(N, n_target)``."""
        (y,) = self.fmap.value(z, u.T, *p)
        return np.asarray(y).T

    def _observed_violation(self, batch: Batch, goals: np.ndarray) -> np.ndarray:
        """Largest violation of each step's constraints by the observed actions."""
        fm = self._casadi_map
        ns, na = fm.n_state, fm.n_action
        viol = np.zeros(batch.n)
        bad = ~np.isfinite(goals).all(axis=1)
        U = np.where(bad[:, None], 0.0, goals).T
        for t, (pol, fn) in enumerate(zip(self._pols, self._violation, strict=True)):
            if getattr(pol, "auxiliaries", ()):
                continue  # the auxiliaries are not observed: the residual decides
            lo, hi = pol.constraint_bounds
            if lo.size == 0:
                continue
            p_t = [batch.p[_index_of(q, fm.layout.symbols)] for q in pol.params]
            S, A = batch.z[t * ns : (t + 1) * ns], batch.y[t * na : (t + 1) * na]
            if isinstance(self.fmap, _BatchedQPMap):
                g = self.fmap.constraint_rows(t, S, U, A, p_t)
            else:
                (g,) = fn(S, U, A, *p_t)
            v = np.maximum(lo[:, None] - g, g - hi[:, None])
            viol = np.maximum(viol, np.nan_to_num(v, nan=np.inf).max(axis=0, initial=0.0))
        return viol

    def solve(self, batch: Batch) -> InverseResult:
        res = super().solve(batch)
        residual = np.where(np.isfinite(res.residual), res.residual, np.inf)
        converged = res.converged & np.isfinite(residual)
        if self.fmap.case == "action" and self._pols:
            viol = self._observed_violation(batch, res.goals)
            infeasible = viol > self.settings.feasibility_tol
            residual = np.where(infeasible, residual + viol, residual)
            converged = converged & ~infeasible
        return dataclasses.replace(res, residual=residual, converged=converged)


# --------------------------------------------------------------------------- dispatch

_EXPLICIT_ONLY = ("analytic", "regularised_analytic", "gauss_newton", "adam", "cem")


def derive_implicit(
    policy: Any,
    dynamics: Dynamics | Sequence[Dynamics] | None,
    horizon: int,
    method: str,
    options: dict[str, Any],
) -> Any:
    """``derive_inverse`` for ``ImplicitPolicy`` (or a sequence of them)."""
    from . import Inverse

    pols = _as_policy_list(policy, horizon)
    classes = {p.problem_class for p in pols}
    cls = "nlp" if "nlp" in classes else ("qp" if "qp" in classes else "lp")
    if method == "auto":
        method = "dual_lp" if cls == "lp" else "kkt"
    if method in _EXPLICIT_ONLY:
        raise MethodNotApplicableError(
            f"method={method!r} inverts explicit policies; an ImplicitPolicy is inverted with "
            f"'dual_lp' (LPs) or 'kkt' (QPs and NLPs)."
        )
    if method == "dual_lp":
        if cls != "lp":
            raise MethodNotApplicableError(
                f"method='dual_lp' needs a linear objective and linear constraints, but the "
                f"controller is a {cls.upper()}; use method='kkt'."
            )
        if dynamics is not None:
            raise MethodNotApplicableError(
                "method='dual_lp' recovers goals from the observed actions (the LP's "
                "solutions); derive it without dynamics and pass actions= to solve."
            )
        _check_compatible(pols, None)
        ns, nu, na = pols[0].n_state, pols[0].n_goal, pols[0].n_action
        # The inverse LP works on the LP's matrices, and its forward solves go through
        # ohio_opt.solvers: the map needs shapes and params only, no symbolic solver.
        fmap = ForwardMap(
            case="action", horizon=horizon, n_state=ns, n_goal=nu, n_action=na,
            n_input=ns * horizon, n_target=na * horizon,
            layout=ParamLayout.from_groups([list(p.params) for p in pols]),
            z=None, u=None, p=(), y=None, implicit=True,
        )
        settings = DualLP.make_settings(options)
        if any(p.auxiliaries for p in pols):
            from .auxiliary_lp import AuxiliaryDualLP

            return Inverse(fmap, AuxiliaryDualLP(fmap, settings, pols))
        return Inverse(fmap, DualLP(fmap, settings, pols))
    if cls == "lp":
        raise MethodNotApplicableError(
            "method='kkt' does not apply to an LP: its solution is piecewise constant in the "
            "goal, so the sensitivities vanish; use method='dual_lp'."
        )
    fmap = compose(pols, dynamics, horizon, policy_function=solver_function)
    settings = KKT.make_settings(options)
    return Inverse(fmap, KKT(fmap, settings, pols, _as_dynamics_list(dynamics, horizon)))
