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
after the horizon through the dynamics) is evaluated with CasADi's own solvers inside the
map: ``qrqp`` for QPs, ``sqpmethod`` over ``qrqp`` for NLPs; their parametric
sensitivities (the implicit function theorem on the active-set KKT system, computed by
CasADi) give the Jacobian, and the batched Gauss-Newton of ``numerical.py`` runs on it.
Where an active constraint saturates the action the sensitivity vanishes; such
transitions go to the CEM fallback like a clipped explicit controller, and whatever
cannot be reproduced is flagged in ``converged``. (IPOPT is not used here: through
CasADi 3.8 its solution sensitivities come back as zeros.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .._batch import BatchedFunction, ParamLayout
from ..errors import InputError, MethodNotApplicableError
from ..symbolic import Dynamics, ImplicitPolicy
from .base import Batch, InverseMethod, InverseResult
from .numerical import GaussNewton, GaussNewtonSettings
from .problem import ForwardMap, _as_policy_list, _check_compatible, _index_of, compose

__all__ = ["derive_implicit", "DualLP", "DualLPSettings", "KKT", "solver_function"]

# Solver settings for the forward solves inside the map (quiet, tight).
_QRQP_OPTIONS: dict[str, Any] = {"print_iter": False, "print_header": False, "print_info": False,
                 "error_on_fail": False}
_SQP_OPTIONS: dict[str, Any] = {
    "qpsol": "qrqp",
    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                      "error_on_fail": False},
    "print_time": False,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "error_on_fail": False,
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
    MPC's plan and predicted states) and only the applied action is returned. QPs use ``qrqp``, NLPs ``sqpmethod``, both through CasADi, so that the function can
    be differentiated (parametric sensitivities). LPs are not built here: their inverse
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
class DualLPSettings:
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

    def validate(self) -> None:
        for name in ("feasibility_tol", "gap_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be positive, got {v!r}.")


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
    """Read the LP's matrices off the declaration; refuse what the inverse LP cannot take."""
    a, u = policy.action, policy.goal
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
        ca.substitute(g, a, ca.DM.zeros(policy.n_action)), u, ca.DM.zeros(policy.n_goal)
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
    nonneg = np.zeros(policy.n_action, dtype=bool)
    nonneg[first[bound_row]] = True
    fn = ca.Function("lp_vectors", [policy.state, *policy.params], [c, e])
    return _LPData(G_, H_, is_eq, nonneg, ~bound_row, BatchedFunction(fn))


class DualLP(InverseMethod):
    """Inverse LP: goals that make the observed actions optimal (observed-action case)."""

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
        res = self._inverse.solve(
            X,
            c=np.hstack(cs),
            b0_ub=np.hstack(b_ub),
            b0_eq=np.hstack(b_eq) if self._A_eq.shape[0] else None,
        )
        # Negative observed actions declared non-negative are infeasible: flag them.
        feasible = np.all(np.hstack([np.where(d.nonneg, batch.y[t * na:(t + 1) * na].T, 0)
                                     for t, d in enumerate(self._steps)]) >= -1e-9, axis=1)
        residual = np.where(feasible, res.residual, np.inf)
        return InverseResult(
            goals=res.u,
            residual=residual,
            converged=res.converged & feasible,
            iterations=np.zeros(batch.n, dtype=int),
            method=self.name,
            fallback_used=np.zeros(batch.n, dtype=bool),
        )


# --------------------------------------------------------------------------- KKT


class KKT(GaussNewton):
    """Gauss-Newton through the KKT sensitivities of a QP/NLP controller."""

    name = "kkt"
    Settings = GaussNewtonSettings

    @classmethod
    def applies_to(cls, fmap: Any) -> str | None:
        if not getattr(fmap, "implicit", False):
            return "method='kkt' inverts optimisation-based controllers (ImplicitPolicy)"
        return None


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
        return Inverse(fmap, DualLP(fmap, settings, pols))
    if cls == "lp":
        raise MethodNotApplicableError(
            "method='kkt' does not apply to an LP: its solution is piecewise constant in the "
            "goal, so the sensitivities vanish; use method='dual_lp'."
        )
    fmap = compose(pols, dynamics, horizon, policy_function=solver_function)
    settings = KKT.make_settings(options)
    return Inverse(fmap, KKT(fmap, settings))
