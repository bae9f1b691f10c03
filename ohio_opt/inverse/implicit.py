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

Set-valued inverses. Where a constraint holds the observed action, a whole range of
goals gives it. ``kkt`` (batched QPs, observed-action case) reads the rank off the
reduced sensitivity on the observation's active set and fills ``goal_range`` with a
ratio test on the multipliers and slacks (``observed_identifiability``); in the state
case it does the same on the window rolled out at the recovered goal (its states and
actions, ``_BatchedQPMap.rollout``), keeping the smaller of that rank and the state
Jacobian's. It also inverts
the relaxed QPs that drop the constraints the observed action leaves slack (which no
reproducing goal can activate, see ``_BatchedQPMap.observe``), so an iterate cannot stall
where such a bound holds its action. ``dual_lp`` fills ``goal_range`` with the goals
that keep the observed action optimal along each component (``DualLPSettings.
goal_ranges``) and lowers ``rank`` by the components it leaves free. A prior
(``solve(..., prior=)``) is the way to pick one goal of such a range.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .._batch import BatchedFunction
from .._validation import as_real_array, positive_int, real
from ..declarations import Dynamics, ImplicitPolicy
from ..declarations.forward import (
    LPData,
    LPForward,
    QPStep,
    QuietFunction,
    _Affine,
    _pure,
    lp_data,
    lp_structure_reason,
    solver_output,
    warn_failed_rows,
)
from ..errors import InputError, InverseError, MethodNotApplicableError
from .contract import Batch, InverseMethod, MethodSettings, tolerance_of
from .identifiability import jacobian_rank, lp_tight_rank
from .numerical import GaussNewton, GaussNewtonSettings
from .problem import ForwardMap, ImplicitMap, _index_of
from .result import InverseResult

__all__ = ["DualLP", "DualLPSettings", "KKT", "KKTSettings", "lp_reason"]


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
    goal_ranges: bool = True
    """Compute ``InverseResult.goal_range``: per recovered goal component, the interval
    over which (the other components held) the observed action stays optimal. Computed
    where the certified goal has full rank, the case the rank cannot tell from a
    determined goal (NaN rows elsewhere: a rank below ``n_goal`` already says the goal
    is not determined): without auxiliaries by a ratio test and, where the tight rows
    change, one LP over the duals (``DualLP._ranges``); with auxiliaries by LP probes
    along each component (``InverseLPMethod.goal_ranges``). ``False`` skips them
    (``goal_range`` None), saving those solves."""

    def validate(self) -> None:
        real(self.feasibility_tol, "feasibility_tol", minimum=0.0)
        real(self.gap_tol, "gap_tol", minimum=0.0)
        positive_int(self.max_alternations, "max_alternations")
        positive_int(self.block_size, "block_size")
        for name in ("closed_form_certificate", "goal_ranges"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise InputError(
                    f"{name} must be True or False, got {getattr(self, name)!r}."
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


def _check_bounded(policy: ImplicitPolicy, d: LPData) -> None:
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


def lp_reason(fmap: ImplicitMap) -> str | None:
    """Why the inverse LP (``dual_lp``) does not apply to ``fmap``, or None."""
    if fmap.problem_class != "lp":
        return (f"it needs a linear objective and linear constraints, but the controller is "
                f"a {fmap.problem_class.upper()}; use method='kkt'")
    if fmap.dynamics is not None:
        return ("it recovers goals from the observed actions (the LP's solutions); derive "
                "it without dynamics and pass actions= to solve")
    seen: set[int] = set()
    for p in fmap.policies:
        if id(p) not in seen:
            seen.add(id(p))
            reason = lp_structure_reason(p)
            if reason is not None:
                return reason
    return None


def lp_steps(policies: tuple[ImplicitPolicy, ...]) -> list[LPData]:
    """Each step's LP matrices (shared between repeated policies), checked bounded."""
    cache: dict[int, LPData] = {}
    for p in policies:
        if id(p) not in cache:
            cache[id(p)] = lp_data(p)
            _check_bounded(p, cache[id(p)])
    return [cache[id(p)] for p in policies]


def lp_forward(fmap: ImplicitMap, steps: list[LPData], z: np.ndarray, u: np.ndarray,
               p: list[np.ndarray], solvers: dict[int, LPForward]) -> list[np.ndarray]:
    """Each step's LP solutions ``(N, n_decision)`` under goals ``u`` (HiGHS through
    ``ohio_opt.solvers``), NaN rows where infeasible or unbounded; ``solvers`` caches
    one ``LPForward`` per distinct step."""
    ns = fmap.n_state
    out = []
    for t, d in enumerate(steps):
        if id(d) not in solvers:
            solvers[id(d)] = LPForward(d)
        p_t = [p[_index_of(q, fmap.layout.symbols)] for q in fmap.policies[t].params]
        out.append(solvers[id(d)].solve(z[t * ns : (t + 1) * ns], u, p_t))
    return out


class InverseLPMethod(InverseMethod):
    """What both ``dual_lp`` variants share: the name, settings and applicability.

    ``dual_lp`` is registered twice, for LPs without and with auxiliary decision
    variables (:class:`DualLP`, :class:`~ohio_opt.inverse.auxiliary_lp.AuxiliaryDualLP`);
    ``auxiliaries`` says which one a subclass is, and exactly one applies to an LP.
    """

    name = "dual_lp"
    Settings = DualLPSettings
    controllers = "implicit"
    auto = True
    auxiliaries: bool = False

    @classmethod
    def check(cls, fmap: Any) -> str | None:
        reason = lp_reason(fmap)
        if reason is not None:
            return reason
        if any(p.auxiliaries for p in fmap.policies) == cls.auxiliaries:
            return None
        if cls.auxiliaries:
            return "the LP has no auxiliary decision variables (the plain inverse LP applies)"
        return ("the LP has auxiliary decision variables, which the auxiliary-variable "
                "inverse LP handles")

    def __init__(self, fmap: ImplicitMap, settings: DualLPSettings) -> None:
        super().__init__(fmap, settings)
        # The L1 prior's LPs, built on first use (the subclasses set the matrices).
        self._cert_lp: Any = None
        self._goal_lps: dict[bytes, Any] = {}
        self._A_ub: Any = None
        self._A_eq: Any = None
        self._B_ub: Any = None
        self._B_eq: Any = None

    def _window_value(self, batch: Batch, U: np.ndarray) -> np.ndarray:
        """The LPs' optimal value (summed over the window) at goals ``U`` ``(N, nu)``;
        NaN where a step is infeasible or unbounded."""
        fm = self.fmap
        ns = fm.n_state
        steps = self._steps  # type: ignore[attr-defined]
        xs = lp_forward(fm, steps, batch.z, U, batch.p, self._forward_lps)  # type: ignore[attr-defined]
        total = np.zeros(batch.n)
        for t, (d, x) in enumerate(zip(steps, xs, strict=True)):
            p_t = [batch.p[_index_of(q, fm.layout.symbols)] for q in fm.policies[t].params]
            c, _ = d.c_and_e(batch.z[t * ns : (t + 1) * ns], *p_t)
            total += np.einsum("ij,ij->i", np.asarray(c).T, x)
        return total

    def goal_ranges(self, batch: Batch, goals: np.ndarray, rows: np.ndarray,
                    restricted: Any) -> np.ndarray:
        """``InverseResult.goal_range`` ``(N, nu, 2)`` of the transitions ``rows``.

        Along each goal component ``k`` (the others held at the recovered goal) and each
        sign, the observed action stays optimal at ``u + t e_k`` exactly when its best
        completion (``restricted(rows, U)``: the least cost of an LP solution whose
        action is the observed one, ``inf`` where none is feasible) costs no more than
        the LP's optimum there (within ``1e-8 (1 + |optimum|)``). The step is tried at
        ``1e-3 (1 + |u_k|)`` (the resolution: shorter intervals read as zero), grown by
        32x while the action stays optimal (beyond ``1e6 (1 + |u_k|)`` the end is
        infinite), then bisected 30 times: an inner bound of the interval through ``u``
        on which the action is optimal. All probes of a round are one batch of HiGHS
        solves. Rows outside ``rows`` are NaN.
        """
        s = self.settings
        N, k = goals.shape
        out = np.full((N, k, 2), np.nan)
        idx = np.flatnonzero(rows & np.isfinite(goals).all(axis=1))
        out[idx] = goals[idx][:, :, None]
        if idx.size == 0 or k == 0:
            return out
        lower = np.full(k, -np.inf) if s.lower is None else np.broadcast_to(
            np.asarray(s.lower, float), (k,))
        upper = np.full(k, np.inf) if s.upper is None else np.broadcast_to(
            np.asarray(s.upper, float), (k,))
        R = np.repeat(idx, 2 * k)
        K = np.tile(np.repeat(np.arange(k), 2), idx.size)
        sign = np.tile([-1.0, 1.0], idx.size * k)
        u_k = goals[R, K]
        scale = 1.0 + np.abs(u_k)
        room = np.where(sign > 0, upper[K] - u_k, u_k - lower[K])  # to the goal bounds

        def optimal(sel: np.ndarray, t: np.ndarray) -> np.ndarray:
            if sel.size == 0:
                return np.zeros(0, dtype=bool)
            U = goals[R[sel]].copy()
            U[np.arange(sel.size), K[sel]] += sign[sel] * t
            best = restricted(R[sel], U)
            out = np.zeros(sel.size, dtype=bool)
            need = np.flatnonzero(np.isfinite(best))  # feasible completions only
            if need.size:
                value = self._window_value(batch.take(R[sel[need]]), U[need])
                with np.errstate(invalid="ignore"):
                    out[need] = best[need] <= value + 1e-8 * (1.0 + np.abs(value))
            return out

        t0 = np.minimum(1e-3 * scale, room)
        good = np.zeros(R.size)
        bad = np.full(R.size, np.inf)
        probe = np.flatnonzero(t0 > 0)
        ok = optimal(probe, t0[probe])
        good[probe[ok]] = t0[probe[ok]]
        bad[probe[~ok]] = t0[probe[~ok]]
        bad[t0 <= 0] = 0.0
        growing = probe[ok]
        far = 1e6 * scale
        while growing.size:
            t = np.minimum(32.0 * good[growing], room[growing])
            stop = (t <= good[growing]) | (good[growing] >= far[growing])
            ends = growing[stop]
            # At the goal bounds the interval ends there; beyond ``far`` it is unbounded.
            good[ends] = np.where(good[ends] >= far[ends], np.inf, good[ends])
            bad[ends] = np.where(np.isinf(good[ends]), np.inf, good[ends])
            growing, t = growing[~stop], t[~stop]
            ok = optimal(growing, t)
            good[growing[ok]] = t[ok]
            bad[growing[~ok]] = t[~ok]
            growing = growing[ok]
        split = np.flatnonzero(np.isfinite(bad) & (bad > good) & (good > 0))
        for _ in range(30):
            if split.size == 0:
                break
            mid = 0.5 * (good[split] + bad[split])
            ok = optimal(split, mid)
            good[split[ok]] = mid[ok]
            bad[split[~ok]] = mid[~ok]
        end = goals[R, K] + sign * good
        lo = np.where(sign < 0, end, np.nan).reshape(idx.size, k, 2)[:, :, 0]
        hi = np.where(sign > 0, end, np.nan).reshape(idx.size, k, 2)[:, :, 1]
        out[idx, :, 0], out[idx, :, 1] = lo, hi
        return out

    def _certificate_lp(self) -> Any:
        """The LP over the duals ``(lam >= 0, mu)`` of the L1 prior (built on first use).

        Reduced costs ``c + A^T lam`` non-negative, zero where the observed ``x > 0``;
        ``lam`` zero on rows that no goal can make tight; per-call cost ``sum_r w_r lam_r``
        with ``w_r`` the slack the prior goal leaves on row ``r`` over ``|B_r|_1`` (how far
        binding the row moves the goal from the prior), so the certificate prefers rows
        the prior already (nearly) makes tight.
        """
        if self._cert_lp is None:
            from ohio_opt.solvers import LinearProgram

            m_ub, m_eq = self._A_ub.shape[0], self._A_eq.shape[0]
            At = sp.hstack([self._A_ub.T, self._A_eq.T], format="csr")
            self._cert_lp = LinearProgram(
                c=np.zeros(m_ub + m_eq),
                A_ub=sp.vstack([-At, At], format="csr"),
                b_ub=np.zeros(2 * At.shape[0]),
                lb=np.concatenate([np.zeros(m_ub), np.full(m_eq, -np.inf)]),
                ub=np.inf,
            )
        return self._cert_lp

    def _goal_lp(self, W: np.ndarray) -> Any:
        """The LP over ``(u, t)`` of the L1 prior with weight ``W`` (cached per weight).

        Rows: ``-B u <= b0 - A x`` (the observed ``x`` feasible at ``u``), ``B u <= A x -
        b0`` on the rows the certificate binds (``+inf`` elsewhere), ``W u - t <= W g0``
        and ``-W u - t <= -W g0``; the equalities ``B_eq u = A_eq x - b0_eq``; minimise
        ``sum t = |W (u - g0)|_1``, inside the goal bounds.
        """
        key = W.tobytes()
        if key not in self._goal_lps:
            from ohio_opt.solvers import LinearProgram

            B_ub, B_eq = self._B_ub, self._B_eq
            m_ub, m_eq, k = B_ub.shape[0], B_eq.shape[0], B_ub.shape[1]
            eye = sp.eye(k, format="csr")
            Wm = sp.csr_matrix(W)
            none = sp.csr_matrix((m_ub, k))
            A = sp.vstack([sp.hstack([-B_ub, none]), sp.hstack([B_ub, none]),
                           sp.hstack([Wm, -eye]), sp.hstack([-Wm, -eye])], format="csr")
            s = self.settings
            lower = np.full(k, -np.inf) if s.lower is None else np.broadcast_to(
                np.asarray(s.lower, float), (k,))
            upper = np.full(k, np.inf) if s.upper is None else np.broadcast_to(
                np.asarray(s.upper, float), (k,))
            if len(self._goal_lps) >= 8:
                self._goal_lps.clear()
            self._goal_lps[key] = LinearProgram(
                c=np.concatenate([np.zeros(k), np.ones(k)]),
                A_ub=A,
                b_ub=np.zeros(A.shape[0]),
                A_eq=sp.hstack([B_eq, sp.csr_matrix((m_eq, k))], format="csr") if m_eq
                else None,
                b_eq=np.zeros(m_eq) if m_eq else None,
                lb=np.concatenate([lower, np.zeros(k)]),
                ub=np.concatenate([upper, np.full(k, np.inf)]),
            )
        return self._goal_lps[key]

    def _l1_prior(
        self, g0: np.ndarray, W: np.ndarray, X: np.ndarray, C: np.ndarray,
        b0_ub: np.ndarray, b0_eq: np.ndarray, goals: np.ndarray, residual: np.ndarray,
        converged: np.ndarray, duals: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Goals nearest ``g0`` in ``|W (u - g0)|_1`` that keep the observed action optimal.

        ``X`` is the split-space primal (with auxiliaries, the completed one), ``goals``,
        ``residual``, ``converged`` the certified solution and ``duals`` its certificate
        ``(N, m_ub + m_eq)`` (None: the certificate LP must find one).
        Runs on the certified transitions (the others keep their goal): a
        certificate that binds rows the prior (nearly) makes tight, then the goal LP
        (``_certificate_lp``, ``_goal_lp``), each through ``LinearProgram.solve_many`` for
        the batch. A goal is kept where the observed action is feasible and optimal for it
        (the duality gap of the certificate within ``gap_tol``); elsewhere the certified
        goal stays. Only goals optimal under the chosen certificate are searched, a convex
        part of the (in general non-convex) set of goals that make the action optimal.
        """
        from ohio_opt.solvers import Status

        s = self.settings
        goals, residual = goals.copy(), residual.copy()
        converged = converged.copy()
        rows = np.flatnonzero(converged)
        scale_w = float(np.abs(W).max(initial=0.0))
        if rows.size == 0 or scale_w == 0.0:
            return goals, residual, converged
        # A positive factor does not move the minimiser; HiGHS drops entries below 1e-9.
        W = W / scale_w
        A_ub, A_eq, B_ub, B_eq = self._A_ub, self._A_eq, self._B_ub, self._B_eq
        m_ub, m_eq, k = A_ub.shape[0], A_eq.shape[0], B_ub.shape[1]
        x, c, u0, g = X[rows], C[rows], g0[rows], goals[rows]
        ax_ub = np.asarray(A_ub @ x.T).T.reshape(rows.size, m_ub)
        ax_eq = np.asarray(A_eq @ x.T).T.reshape(rows.size, m_eq)
        bu, be = b0_ub[rows], b0_eq[rows]
        tol = s.feasibility_tol * (1.0 + np.abs(ax_ub))
        controlled = np.asarray(abs(B_ub).sum(axis=1)).reshape(-1) > 0
        slack_obs = bu - ax_ub  # slack of uncontrolled rows, the same for every goal
        slack_g0 = bu + np.asarray(B_ub @ u0.T).T.reshape(rows.size, m_ub) - ax_ub
        cert_lp = self._certificate_lp()
        pos = x > 1e-9 * (1.0 + np.abs(x).max(axis=1, keepdims=True))
        # rc = c + A^T lam >= 0 everywhere and <= 0 where x > 0.
        b_cert = np.hstack([c, np.where(pos, -c, np.inf)])
        lam_ub_cap = np.where(~controlled[None, :] & (slack_obs > tol), 0.0, np.inf)
        # Binding row r moves the goal by about its slack at g0 over |B_r|: that is the cost.
        b_norm = np.asarray(abs(B_ub).sum(axis=1)).reshape(-1)
        weight = np.where(slack_g0 > tol, slack_g0, 0.0) / np.maximum(b_norm, 1e-300)
        cost = np.hstack([np.where(controlled[None, :], weight, 0.0),
                          np.zeros((rows.size, m_eq))])
        cert = cert_lp.solve_many(
            c=cost, b_ub=b_cert,
            ub=np.hstack([lam_ub_cap, np.full((rows.size, m_eq), np.inf)]), basis=False)
        ok_cert = np.array([st is Status.OPTIMAL for st in cert.status], dtype=bool)
        fallback = np.zeros((rows.size, m_ub + m_eq)) if duals is None else duals[rows]
        lam = np.where(ok_cert[:, None], np.nan_to_num(cert.x, nan=0.0), fallback)
        lam_ub = np.maximum(lam[:, :m_ub], 0.0)
        bound = lam_ub > 1e-9 * (1.0 + np.abs(lam_ub).max(axis=1, keepdims=True))
        wg0 = u0 @ W.T
        b_goal = np.hstack([bu - ax_ub, np.where(bound, ax_ub - bu, np.inf), wg0, -wg0])
        sol = self._goal_lp(W).solve_many(b_ub=b_goal,
                                 b_eq=(ax_eq - be) if m_eq else None, basis=False)
        ok = np.array([st is Status.OPTIMAL for st in sol.status], dtype=bool)
        u_new = np.where(ok[:, None], np.nan_to_num(sol.x[:, :k], nan=0.0), g)
        # Check the new goals: x feasible, and the certificate's gap within tolerance.
        slack = bu + np.asarray(B_ub @ u_new.T).T.reshape(rows.size, m_ub) - ax_ub
        viol = np.maximum(np.clip(-slack, 0, None).max(axis=1, initial=0.0),
                          np.abs(ax_eq - be - np.asarray(B_eq @ u_new.T).T.reshape(
                              rows.size, m_eq)).max(axis=1, initial=0.0))
        viol = np.maximum(viol, np.clip(-x, 0, None).max(axis=1, initial=0.0))
        rc = c + np.asarray(sp.hstack([A_ub.T, A_eq.T], format="csr") @ lam.T).T
        gap = (np.einsum("ij,ij->i", x, np.maximum(rc, 0.0))
               + np.einsum("ij,ij->i", lam_ub, np.maximum(slack, 0.0)))
        scale = 1.0 + np.abs(np.einsum("ij,ij->i", c, x))
        good = ok & (viol <= s.feasibility_tol) & (gap <= s.gap_tol * scale)
        if duals is None:
            good &= ok_cert
        sel = rows[good]
        goals[sel] = u_new[good]
        residual[sel] = viol[good] + gap[good] / scale[good]
        converged[sel] = True
        return goals, residual, converged


class DualLP(InverseLPMethod):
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

    def __init__(self, fmap: ImplicitMap, settings: DualLPSettings) -> None:
        super().__init__(fmap, settings)
        from ohio_opt.solvers import InverseLP, InverseLPSettings

        datas = lp_steps(fmap.policies)
        self._steps = datas
        self._params = [list(p.params) for p in fmap.policies]
        self._forward_lps: dict[int, LPForward] = {}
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

        Infeasible or unbounded instances give NaN rows (a warning says which).
        """
        out = np.hstack(lp_forward(self.fmap, self._steps, z, u, p, self._forward_lps))
        warn_failed_rows(out, "forward")
        return out

    def standard_form(self, batch: Batch) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                   np.ndarray]:
        """``(X, C, b0_ub, b0_eq)`` per transition in the split (non-negative) variables:
        the observed actions, the costs and the constraints' offsets of every step,
        stacked over the window (what the inverse LP and ``calibrate``'s LP read)."""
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
        return np.hstack(xs), np.hstack(cs), np.hstack(b_ub), np.hstack(b_eq)

    def solve(self, batch: Batch) -> InverseResult:
        X, C, b0_ub, b0_eq_all = self.standard_form(batch)
        res_lp = self._inverse.solve(
            X,
            c=C,
            b0_ub=b0_ub,
            b0_eq=b0_eq_all if self._A_eq.shape[0] else None,
        )
        b0_eq = b0_eq_all if self._A_eq.shape[0] else np.zeros((batch.n, 0))
        goals, residual, converged = res_lp.u, res_lp.residual, res_lp.converged
        if batch.prior is not None and batch.prior_weight is not None:
            goals, residual, converged = self._l1_prior(
                batch.prior, batch.prior_weight, X, C, b0_ub, b0_eq, goals,
                residual, converged, np.hstack([res_lp.duals_ub, res_lp.duals_eq]))
        # Negative observed actions declared non-negative break x >= 0 for every goal:
        # InverseLP counts them in the violation, so the residual measures them.
        rank = lp_tight_rank(self._A_ub, self._B_ub, self._B_eq, X, b0_ub, goals,
                             self.settings.feasibility_tol)
        res = self.result(goals, residual, converged, rank=rank)
        if not self.settings.goal_ranges:
            return res
        duals = np.hstack([res_lp.duals_ub, res_lp.duals_eq]) if batch.prior is None else None
        return with_ranges(res, self._ranges(X, C, b0_ub, b0_eq, goals,
                                             converged & (rank >= goals.shape[1]), duals))

    def _ranges(self, X: np.ndarray, C: np.ndarray, b0_ub: np.ndarray, b0_eq: np.ndarray,
                goals: np.ndarray, rows: np.ndarray, duals: np.ndarray | None
                ) -> np.ndarray:
        """``InverseResult.goal_range`` of an LP without auxiliaries, exactly.

        The observed ``x`` is the whole solution, so along ``u + t e_k`` (``t`` of one
        sign) it stays feasible until a slack row with the goal in it closes (a ratio
        test), and it is infeasible at once where a tight row would be violated (or an
        equality moves). The rows that ``t`` opens leave the tight set, so ``x`` stays
        optimal exactly when a dual certificate exists on the rows that stay tight: the
        certificate of the solve where it puts no weight on the opened rows, else one LP
        over the duals (``_certificate_lp``), batched over the components and signs that
        need it; a transition that already has a free component skips those LPs (its
        undecided ends stay at the goal, an inner bound). Rows outside ``rows`` are NaN.
        """

        s = self.settings
        tol = s.feasibility_tol
        N, k = goals.shape
        out = np.full((N, k, 2), np.nan)
        idx = np.flatnonzero(rows & np.isfinite(goals).all(axis=1))
        if idx.size == 0 or k == 0:
            return out
        A_ub, A_eq, B_ub, B_eq = self._A_ub, self._A_eq, self._B_ub, self._B_eq
        m_ub, m_eq = A_ub.shape[0], A_eq.shape[0]
        n = idx.size
        x, c, u = X[idx], C[idx], goals[idx]
        ax = np.asarray(A_ub @ x.T).T.reshape(n, m_ub)
        slack = b0_ub[idx] + np.asarray(B_ub @ u.T).T.reshape(n, m_ub) - ax
        tight = slack <= tol * (1.0 + np.abs(ax))
        slack = np.maximum(slack, 0.0)
        Bd = B_ub.toarray() if hasattr(B_ub, "toarray") else np.asarray(B_ub, float)
        Be = B_eq.toarray() if hasattr(B_eq, "toarray") else np.asarray(B_eq, float)
        eq_moves = np.any(Be != 0, axis=0) if m_eq else np.zeros(k, dtype=bool)
        lower = np.full(k, -np.inf) if s.lower is None else np.broadcast_to(
            np.asarray(s.lower, float), (k,))
        upper = np.full(k, np.inf) if s.upper is None else np.broadcast_to(
            np.asarray(s.upper, float), (k,))
        pos = x > 1e-9 * (1.0 + np.abs(x).max(axis=1, initial=0.0)[:, None])
        valid = np.zeros(n, dtype=bool)
        lam_ub = np.zeros((n, m_ub))
        if duals is not None:
            lam = np.nan_to_num(duals[idx], nan=0.0)
            At = sp.hstack([A_ub.T, A_eq.T], format="csr")
            rc = c + np.asarray(At @ lam.T).T
            rtol = 1e-7 * (1.0 + np.abs(c).max(axis=1, initial=0.0))[:, None]
            lam_ub = lam[:, :m_ub]
            valid = (np.all(rc >= -rtol, axis=1) & np.all(~pos | (np.abs(rc) <= rtol), axis=1)
                     & np.all(lam_ub >= -rtol, axis=1)
                     & np.all(tight | (lam_ub <= rtol), axis=1))
        heavy = lam_ub > 1e-9 * (1.0 + np.abs(lam_ub).max(axis=1, initial=0.0))[:, None]
        ends = np.zeros((n, k, 2))  # how far each side reaches (>= 0)
        todo_row, todo_end, todo_cap = [], [], []
        for j in range(k):
            if eq_moves[j]:
                continue
            for side, sign in ((0, -1.0), (1, 1.0)):
                sb = sign * Bd[:, j]
                blocked = np.any(tight & (sb < 0), axis=1)
                opened = tight & (sb > 0)
                with np.errstate(divide="ignore", invalid="ignore"):
                    reach = np.where(~tight & (sb < 0), slack / np.abs(sb), np.inf).min(
                        axis=1, initial=np.inf)
                room = (upper[j] - u[:, j]) if sign > 0 else (u[:, j] - lower[j])
                reach = np.minimum(reach, np.maximum(room, 0.0))
                free = ~blocked & (reach > 0)
                certified = ~opened.any(axis=1) | (valid & ~np.any(opened & heavy, axis=1))
                ends[:, j, side] = np.where(free & certified, reach, 0.0)
                need = np.flatnonzero(free & ~certified)
                todo_row.append(need)
                todo_end.append(np.full(need.size, j * 2 + side))
                todo_cap.append(~tight[need] | opened[need])
        if todo_row:
            need, which = np.concatenate(todo_row), np.concatenate(todo_end)
            zero = np.concatenate(todo_cap)
            # A transition with a component already free is not determined: its other
            # ends keep their inner bound (zero reach) rather than cost an LP each.
            keep = ~np.any(ends > 0, axis=(1, 2))[need]
            need, which, zero = need[keep], which[keep], zero[keep]
            if need.size:
                ok = self._certified(c, pos, tight, need, zero)
                j, side = which // 2, which % 2
                signs = np.where(side == 0, -1.0, 1.0)
                # The reach of the certified ones: the same ratio test.
                sbs = signs[:, None] * Bd[:, j].T
                with np.errstate(divide="ignore", invalid="ignore"):
                    reach = np.where(~tight[need] & (sbs < 0), slack[need] / np.abs(sbs),
                                     np.inf).min(axis=1, initial=np.inf)
                room = np.where(signs > 0, upper[j] - u[need, j], u[need, j] - lower[j])
                reach = np.minimum(reach, np.maximum(room, 0.0))
                ends[need[ok], j[ok], side[ok]] = reach[ok]
        out[idx, :, 0] = u - ends[:, :, 0]
        out[idx, :, 1] = u + ends[:, :, 1]
        return out

    def _certified(self, c: np.ndarray, pos: np.ndarray, tight: np.ndarray,
                   need: np.ndarray, zero: np.ndarray) -> np.ndarray:
        """Whether each probe ``need`` (a transition) has a dual certificate that puts no
        weight on its rows ``zero`` ``(k, m_ub)``: one LP per transition first (the least
        weight on every row its probes open; probes it leaves at zero are certified),
        then one LP per remaining probe, each batch through ``solve_many``. A sign test
        first refuses the probes no LP can certify: a positive ``x_j`` with a cost
        ``c_j != 0`` needs a remaining row whose coefficient on ``x_j`` can cancel it
        (opposite sign on an inequality, any on an equality)."""
        m_eq = self._A_eq.shape[0]
        ok = np.zeros(need.size, dtype=bool)
        A_ub = sp.csr_matrix(self._A_ub)
        allowed = (~zero).astype(float)  # the rows a certificate may use
        # (A_ub^T allowed^T)^T: per probe and column, the usable rows of each sign.
        can_lower = np.asarray((A_ub < 0).astype(float).T @ allowed.T).T
        can_raise = np.asarray((A_ub > 0).astype(float).T @ allowed.T).T
        if m_eq:
            any_eq = np.asarray(abs(sp.csr_matrix(self._A_eq)).sum(axis=0)).reshape(-1) > 0
            can_lower = can_lower + any_eq[None, :]
            can_raise = can_raise + any_eq[None, :]
        cj, pj = c[need], pos[need]
        possible = ~np.any(pj & (((cj > 0) & (can_lower == 0)) | ((cj < 0) & (can_raise == 0))),
                           axis=1)
        if not possible.any():
            return ok
        sub = np.flatnonzero(possible)
        ok[sub] = self._certified_lp(c, pos, tight, need[sub], zero[sub])
        return ok

    def _certified_lp(self, c: np.ndarray, pos: np.ndarray, tight: np.ndarray,
                      need: np.ndarray, zero: np.ndarray) -> np.ndarray:
        """The LPs of ``_certified`` (same arguments)."""
        from ohio_opt.solvers import Status

        m_ub, m_eq = self._A_ub.shape[0], self._A_eq.shape[0]
        cert_lp = self._certificate_lp()
        opened = zero & tight[need]
        trans, where = np.unique(need, return_inverse=True)
        where = np.asarray(where).reshape(-1)
        weight = np.zeros((trans.size, m_ub), dtype=bool)
        np.logical_or.at(weight, where, opened)
        sparse = cert_lp.solve_many(
            c=np.hstack([weight.astype(float), np.zeros((trans.size, m_eq))]),
            b_ub=np.hstack([c[trans], np.where(pos[trans], -c[trans], np.inf)]),
            ub=np.hstack([np.where(tight[trans], np.inf, 0.0),
                          np.full((trans.size, m_eq), np.inf)]),
            basis=False)
        found = np.array([st is Status.OPTIMAL for st in sparse.status], dtype=bool)
        lam = np.where(found[:, None], np.nan_to_num(sparse.x[:, :m_ub], nan=0.0), np.inf)
        heavy = lam > 1e-9 * (1.0 + np.where(found, np.abs(np.nan_to_num(
            sparse.x[:, :m_ub], nan=0.0)).max(axis=1, initial=0.0), 0.0))[:, None]
        ok = found[where] & ~np.any(opened & heavy[where], axis=1)
        rest = np.flatnonzero(~ok)
        if rest.size:
            r = need[rest]
            cert = cert_lp.solve_many(
                c=np.zeros(m_ub + m_eq),
                b_ub=np.hstack([c[r], np.where(pos[r], -c[r], np.inf)]),
                ub=np.hstack([np.where(zero[rest], 0.0, np.inf),
                              np.full((rest.size, m_eq), np.inf)]),
                basis=False)
            ok[rest] = np.array([st is Status.OPTIMAL for st in cert.status], dtype=bool)
        return ok


def with_ranges(res: InverseResult, goal_range: np.ndarray) -> InverseResult:
    """``res`` with ``goal_range``, and ``rank`` lowered by the components it leaves free
    (each free coordinate is a direction the data do not see)."""
    width = goal_range[..., 1] - goal_range[..., 0]
    scale = 1.0 + np.abs(np.nan_to_num(res.goals))
    free = np.sum(np.nan_to_num(width, nan=0.0) > 1e-6 * scale, axis=1)
    nu = res.goals.shape[1]
    rank = np.asarray(res.rank)
    rank = np.where((rank >= 0) & (free > 0), np.minimum(rank, nu - free), rank)
    return dataclasses.replace(res, rank=rank, goal_range=goal_range)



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
        real(self.feasibility_tol, "feasibility_tol", minimum=0.0)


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

    Evaluates the ``ImplicitMap`` with the ``value`` / ``value_and_jacobian`` layouts of a
    CasADi ``ForwardMap`` (every other attribute delegated to the ``ImplicitMap``), so
    that Gauss-Newton runs unchanged on it.
    Observed-action case: ``y`` stacks each step's action at its observed state. State
    case: the actions drive the dynamics, and the Jacobian chains through them.
    """

    def __init__(self, fmap: ImplicitMap, pols: list[ImplicitPolicy],
                 dyns: list[Dynamics] | None) -> None:
        self._fmap = fmap
        cache: dict[int, QPStep] = {}
        self._steps = []
        for p in pols:
            if id(p) not in cache:
                cache[id(p)] = QPStep(p)
            self._steps.append(cache[id(p)])
        self._pol_params = [list(p.params) for p in pols]
        self._warm = [_WarmStart() for _ in pols]
        self._hash_vector = np.zeros(0)
        # While a solve runs (``observe``): per step, the rows the observed actions leave
        # slack, found by the hash of each transition's inputs (sorted keys, masks).
        self._relax: list[tuple[np.ndarray, np.ndarray]] | None = None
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

    def observe(self, batch: Batch | None, tol: float) -> None:
        """Invert on the relaxed QPs of ``batch``'s observed actions (None: the true ones).

        In the observed-action case a constraint that involves neither the goal nor an
        auxiliary and that the observed action leaves slack is inactive at every goal that
        reproduces the action. Dropping it per transition leaves those goals' solutions
        unchanged (the observed action is feasible for it and optimal without it), and
        removes the flat regions where the constraint would hold an iterate's action
        with a vanishing Jacobian (a bound the observed action is far from). Transitions
        are found again by the hash of their inputs; transitions sharing a hash keep only
        the rows slack for all of their observations.
        """
        if batch is None or self._dyns is not None:
            self._relax = None
            return
        fm = self._fmap
        ns, na = fm.n_state, fm.n_action
        keys = self._row_keys(batch.z, tuple(batch.p))
        uniq, inverse = np.unique(keys, return_inverse=True)
        inverse = np.asarray(inverse).reshape(-1)
        out = []
        for t, st in enumerate(self._steps):
            S = batch.z[t * ns : (t + 1) * ns].T
            A = batch.y[t * na : (t + 1) * na].T
            slack = st.observed_slack(S, A, self._p(self._pol_params[t], tuple(batch.p)), tol)
            mask = np.ones((uniq.size, st.m), dtype=bool)
            np.logical_and.at(mask, inverse, slack)
            out.append((uniq, mask))
        self._relax = out

    def _relaxed(self, t: int, keys: np.ndarray) -> np.ndarray | None:
        if self._relax is None:
            return None
        uniq, mask = self._relax[t]
        if uniq.size == 0:
            return None
        pos = np.minimum(np.searchsorted(uniq, keys), uniq.size - 1)
        return mask[pos] & (uniq[pos] == keys)[:, None]

    def _solve_step(self, t: int, keys: np.ndarray, W: np.ndarray, p: tuple[np.ndarray, ...],
                    jac: bool, cols: slice) -> tuple[np.ndarray, np.ndarray | None]:
        st = self._steps[t]
        start, pos = self._warm[t].get(keys)
        x, dx, act = st.solve(W, self._p(self._pol_params[t], p), jac, start, cols,
                              relax=self._relaxed(t, keys))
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

    def rollout(self, z: np.ndarray, U: np.ndarray, p: tuple[np.ndarray, ...]
                ) -> tuple[np.ndarray, np.ndarray]:
        """State case: each step's states ``(H * ns, N)`` and actions ``(H * na, N)`` of
        the window at the goals ``U`` ``(N, nu)``, laid out as the observed-action case's
        ``z`` and ``y``."""
        if self._dyns is None:
            raise InverseError("rollout needs the state case (a controller with dynamics)")
        na = self._fmap.n_action
        keys = self._row_keys(np.asarray(z, dtype=float), p)
        S = z.T
        states, actions = [], []
        for t, dyn in enumerate(self._dyns):
            x, _ = self._solve_step(t, keys, np.hstack([S, U]), p, False, slice(None))
            states.append(S)
            actions.append(x[:, :na])
            S, _ = dyn(np.hstack([S, x[:, :na]]), self._p(self._dyn_params[t], p))
        return np.hstack(states).T, np.hstack(actions).T

    def value(self, z: np.ndarray, uT: np.ndarray, *p: np.ndarray) -> list[np.ndarray]:
        y, _ = self._run(z, uT, p, False)
        return [y.T]

    def value_and_jacobian(self, z: np.ndarray, uT: np.ndarray, *p: np.ndarray
                           ) -> list[np.ndarray]:
        y, J = self._run(z, uT, p, True)
        if J is None:  # _run returns the Jacobian whenever it is asked for
            raise InverseError("the batched QP map returned no Jacobian")
        N, ny, nu = J.shape
        return [y.T, J.transpose(1, 0, 2).reshape(ny, N * nu)]


class _QuietMap:
    """A CasADi ``ForwardMap`` whose evaluations print nothing (``captured``): every
    other attribute is the map's own."""

    def __init__(self, fmap: ForwardMap) -> None:
        self._fmap = fmap
        self.value = QuietFunction(fmap.value)
        self.value_and_jacobian = QuietFunction(fmap.value_and_jacobian)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fmap, name)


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
    final goal), and the other transitions of the batch are unaffected; ``forward``
    warns once per call how many rows have no solution, and which. What CasADi prints
    is captured and summarised in one warning per call.

    With batched QPs in the observed-action case the inverse runs on the relaxed QPs
    (per transition, the constraints free of the goal and of auxiliaries that the
    observed action leaves slack are dropped; they cannot be active at any goal that
    reproduces it); the residual reported is the true controller's. There, too,
    ``rank`` is that of the reduced sensitivity on the observation's active set and
    ``goal_range`` the interval per component over which the action stays the observed
    one (``observed_identifiability``); other paths leave ``goal_range`` None.
    """

    name = "kkt"
    Settings = KKTSettings

    controllers = "implicit"
    auto = True

    @classmethod
    def check(cls, fmap: Any) -> str | None:
        if fmap.problem_class == "lp":
            return ("it does not apply to an LP: its solution is piecewise constant in the "
                    "goal, so the sensitivities vanish; use method='dual_lp'")
        return None

    def __init__(self, fmap: ImplicitMap, settings: KKTSettings) -> None:
        self._declared = fmap
        self._pols = list(fmap.policies)
        dyns = None if fmap.dynamics is None else list(fmap.dynamics)
        batched: _BatchedQPMap | None = None
        if settings.qp_solver == "batched" and fmap.problem_class == "qp":
            try:
                batched = _BatchedQPMap(fmap, self._pols, dyns)
            except MethodNotApplicableError:
                pass  # matrices that move with the state or goal: CasADi per transition
        # Gauss-Newton runs on the batched QP map, or on CasADi's solvers inside the map
        # (whose printed output is captured and summarised once per call).
        super().__init__(_QuietMap(fmap.casadi) if batched is None else batched, settings)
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

    @property
    def _casadi_map(self) -> ForwardMap:
        """The forward map through CasADi's solvers (built on first use)."""
        return self._declared.casadi

    def _observed_violation(self, batch: Batch, goals: np.ndarray) -> np.ndarray:
        """Largest violation of each step's constraints by the observed actions."""
        fm = self._declared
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

    def forward(self, z: np.ndarray, u: np.ndarray, p: list[np.ndarray]) -> np.ndarray:
        """What the controller produces under goals ``u``; NaN rows where its problem has
        no solution (a warning says how many and which)."""
        with solver_output("forward"):
            out = super().forward(z, u, p)
        warn_failed_rows(out, "forward")
        return out

    def solve(self, batch: Batch) -> InverseResult:
        with solver_output("solve"):
            return self._solve(batch)

    def _solve(self, batch: Batch) -> InverseResult:
        fm = self.fmap
        relaxed = isinstance(fm, _BatchedQPMap) and fm.case == "action"
        if relaxed and isinstance(fm, _BatchedQPMap):
            fm.observe(batch, self.settings.feasibility_tol)
        try:
            res = super().solve(batch)
        finally:
            if relaxed and isinstance(fm, _BatchedQPMap):
                fm.observe(None, 0.0)
        residual = np.where(np.isfinite(res.residual), res.residual, np.inf)
        converged = res.converged & np.isfinite(residual)
        changes: dict[str, Any] = {}
        if relaxed and isinstance(fm, _BatchedQPMap) and batch.n:
            # The relaxed QPs reproduce the observation exactly where the true ones do;
            # report the true controller's residual, and trust no goal where they differ.
            true, rank, goal_range = observed_identifiability(
                fm, batch, res.goals, self.settings.feasibility_tol)
            tol = tolerance_of(batch, self.settings.tolerance)
            converged = converged & (np.abs(true - residual) <= tol)
            residual = true
            goal_range[~converged] = np.nan
            old_rank = np.full(batch.n, -1) if res.rank is None else res.rank
            changes = {"rank": np.where(converged, rank, old_rank), "goal_range": goal_range}
        elif isinstance(fm, _BatchedQPMap) and fm._dyns is not None and batch.n:
            # State case: a goal that keeps every step's action keeps the window's states,
            # so the observed-action view of the window rolled out at the recovered goal
            # (its states and actions) gives ranges and an active-set rank that the state
            # Jacobian alone misses where Gauss-Newton stopped on the edge of a flat set
            # (a constraint tight with a zero multiplier).
            U = np.where(np.isfinite(res.goals), res.goals, 0.0)
            Z, Y = fm.rollout(batch.z, U, tuple(batch.p))
            view = dataclasses.replace(batch, z=Z, y=Y)
            _, rank, goal_range = observed_identifiability(
                fm, view, res.goals, self.settings.feasibility_tol)
            goal_range[~converged] = np.nan
            old_rank = np.full(batch.n, -1) if res.rank is None else res.rank
            changes = {"rank": np.where(converged, np.minimum(rank, old_rank), old_rank),
                       "goal_range": goal_range}
        if self.fmap.case == "action" and self._pols:
            viol = self._observed_violation(batch, res.goals)
            infeasible = viol > self.settings.feasibility_tol
            residual = np.where(infeasible, residual + viol, residual)
            converged = converged & ~infeasible
        return dataclasses.replace(res, residual=residual, converged=converged, **changes)


def observed_identifiability(fm: _BatchedQPMap, batch: Batch, goals: np.ndarray, tol: float
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True residual, rank and per-component goal ranges of QP controllers at ``goals``,
    seen from the observation (one solve of the unrelaxed QPs serves all three).

    At the recovered goal, every constraint the observed action holds tight is kept as
    an equality: the reduced sensitivity of the action to the goal on that active set
    has rank ``rank``; goal directions that only move the active rows' multipliers do
    not move the action. Along a goal component that does not move the action (its
    column of the reduced sensitivity vanishes, at every step of the window) the action
    stays the observed one while the active multipliers keep their signs and the other
    constraints stay satisfied: a ratio test on the first-order change of both (exact
    where the data are affine in the goal) gives the interval ``[lo, hi]``, with
    infinite ends where nothing limits it. Rows tight with a zero multiplier (a goal on
    the edge of the set, where Gauss-Newton typically stops) may be active or not: both
    branches are taken (all such rows active, all released), the rank is the smaller and
    the interval the union. Other components get ``lo == hi == goal``. The intervals
    are inner bounds: beyond them another active set may still explain the action.
    Returns the ``(N,)`` residuals ``|a(goal) - y|`` of the controller (inf where its
    solve fails or the goal is not finite), ``(N,)`` ranks and ``(N, nu, 2)`` ranges
    (-1 and NaN where the goal is not finite).
    """
    from ohio_opt.solvers.batch_qp import solve_qp_batch

    ns, na = fm.n_state, fm.n_action
    N, nu = goals.shape
    rank = np.full(N, -1, dtype=int)
    goal_range = np.full((N, nu, 2), np.nan)
    residual = np.full(N, np.inf)
    idx = np.flatnonzero(np.isfinite(goals).all(axis=1))
    if idx.size == 0:
        return residual, rank, goal_range
    sub = batch.take(idx)
    U = goals[idx]
    keys = fm._row_keys(sub.z, tuple(sub.p))
    steps = []
    sq = np.zeros(idx.size)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for t, st in enumerate(fm._steps):
            S = sub.z[t * ns : (t + 1) * ns].T
            A = sub.y[t * na : (t + 1) * na].T
            P_t = fm._p(fm._pol_params[t], tuple(sub.p))
            W = np.hstack([S, U])
            q, lo, hi = st.bounds(W, P_t)
            start, _ = fm._warm[t].get(keys)
            res = solve_qp_batch(st.P, q, st.C, lo, hi, active=start, cache=st.cache)
            sq += np.sum((res.x[:, :na] - A) ** 2, axis=1)
            x = res.x.copy()
            x[:, :na] = A
            g = x @ st.C.T
            eq = np.broadcast_to(lo == hi, g.shape)
            up = np.isfinite(hi) & (hi - g <= tol * (1 + np.abs(hi)))
            down = np.isfinite(lo) & (g - lo <= tol * (1 + np.abs(lo))) & ~up
            ztol = tol * (1.0 + np.abs(q).max(axis=1, initial=0.0) + np.abs(res.z).max(
                axis=1, initial=0.0))
            degenerate = (up | down) & ~eq & (np.abs(res.z) <= ztol[:, None])
            act_on = res.active.copy()
            act_on[(act_on == 0) & up] = 1
            act_on[(act_on == 0) & down] = -1
            act_off = np.where(degenerate, 0, act_on).astype(np.int8)
            z = np.where(degenerate, 0.0, res.z)
            Lw, gw = st.derivatives_w(W, P_t, slice(ns, None))
            steps.append((st, x, g, lo, hi, eq, z, (act_on, act_off), Lw, gw))
        # Without rows tight at a zero multiplier both branches are one.
        one = all(np.array_equal(on, off) for *_, (on, off), _, _ in steps)
        branches = [_branch(steps, b, na, U.shape) for b in ((0,) if one else (0, 1))]
    J_on, free_on, lo_on, hi_on = branches[0]
    J_off, free_off, lo_off, hi_off = branches[-1]
    finite = np.isfinite(J_on).all(axis=(1, 2)) & np.isfinite(J_off).all(axis=(1, 2))
    r = jacobian_rank(np.where(finite[:, None, None], J_on, 0.0))
    if not one:
        r = np.minimum(r, jacobian_rank(np.where(finite[:, None, None], J_off, 0.0)))
    rank[idx] = np.where(finite, r, -1)
    lo_end = np.minimum(np.where(free_on, U + lo_on, U), np.where(free_off, U + lo_off, U))
    hi_end = np.maximum(np.where(free_on, U + hi_on, U), np.where(free_off, U + hi_off, U))
    goal_range[idx] = np.where(finite[:, None, None], np.stack([lo_end, hi_end], axis=2),
                               np.nan)
    residual[idx] = np.where(np.isfinite(sq), np.sqrt(sq), np.inf)
    return residual, rank, goal_range


def _branch(steps: list[Any], b: int, na: int, shape: tuple[int, int]
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One active-set branch of ``observed_identifiability``: the window's stacked
    reduced sensitivity ``(n, T na, nu)``, which components it leaves free, and the
    ratio test's ``t_lo <= 0 <= t_hi`` along each."""
    from ohio_opt.solvers.batch_qp import active_set_derivatives, fix_active_set

    n_idx, nu = shape
    t_lo, t_hi = np.full((n_idx, nu), -np.inf), np.full((n_idx, nu), np.inf)
    moves, scale = np.zeros((n_idx, nu)), np.zeros((n_idx, nu))
    Js = []
    for st, x, g, lo, hi, eq, z, acts, Lw, gw in steps:
        act = acts[b]
        dx, dz = active_set_derivatives(fix_active_set(st.cache, x, act), Lw, gw)
        J = dx[:, :na, :]
        Js.append(J)
        moves += np.linalg.norm(J, axis=1) ** 2
        scale += np.linalg.norm(dx, axis=1) ** 2 + np.linalg.norm(dz, axis=1) ** 2
        # Each limit is alpha + t beta >= 0 with alpha >= 0: active rows keep their
        # multiplier's sign, inactive rows their bounds.
        dg = np.einsum("mn,Nnk->Nmk", st.C, dx) + np.broadcast_to(gw, (n_idx, st.m, nu))
        on = (act != 0) & ~eq
        alphas = [np.where(on, np.maximum(act * z, 0.0), np.inf),
                  np.where(act == 0, np.maximum(hi - g, 0.0), np.inf),
                  np.where(act == 0, np.maximum(g - lo, 0.0), np.inf)]
        betas = [act.astype(float)[:, :, None] * dz, -dg, dg]
        for alpha, beta in zip(alphas, betas, strict=True):
            alpha = np.where(np.isnan(alpha), np.inf, alpha)[:, :, None]
            big = np.abs(beta) > 1e-12 * (1.0 + np.abs(beta).max(axis=1, keepdims=True))
            limit = np.where(big & np.isfinite(alpha), alpha / np.abs(beta), np.inf)
            t_hi = np.minimum(t_hi, np.where(beta < 0, limit, np.inf).min(axis=1))
            t_lo = np.maximum(t_lo, np.where(beta > 0, -limit, -np.inf).max(axis=1))
    free = (np.sqrt(moves) <= 1e-9 * np.sqrt(scale) + 1e-14) & (t_lo <= t_hi)
    return (np.concatenate(Js, axis=1), free, np.minimum(t_lo, 0.0),
            np.maximum(t_hi, 0.0))
