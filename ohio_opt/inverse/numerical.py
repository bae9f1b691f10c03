"""Numerical inverses of maps that are nonlinear in the goal, batched over transitions.

All three minimise ``|L^T (g(z, u, p) - y)|^2`` over the goal ``u`` for every transition at
once: one mapped CasADi evaluation per iteration serves the whole batch, and transitions
leave the active set as they finish.

- ``gauss_newton``: Levenberg-Marquardt with per-transition damping on CasADi Jacobians,
  projected onto box bounds. Saturated controllers (clipped actions) have zero Jacobians
  where they saturate: transitions the first start leaves unconverged are solved again
  from a batched multi-start (each transition's own candidate goals, all in one run), and
  those still unsolved go to CEM as a fallback by default; each stage keeps the best goal.
- ``adam``: the research code's recipe, Adam with lr 0.01 and early stopping when the loss
  changes by less than 1e-6 at two consecutive 10-step checks, here batched.
- ``cem``: the cross-entropy method (50 samples, 20 % elite, stop after 4 iterations
  without improvement), gradient-free.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import as_real_array, positive_int, real
from ..errors import InputError
from .adam import AdamFields, batched_adam
from .contract import Batch, InverseMethod, MethodSettings, goal_box, initial_goals, tolerance_of
from .identifiability import RANK_RTOL, jacobian_rank, stationary_converged
from .priors import goal_uncertainty, prior_converged, whitener
from .result import InverseResult

__all__ = [
    "GaussNewton",
    "Adam",
    "CEM",
    "GaussNewtonSettings",
    "AdamSettings",
    "CEMSettings",
]

# Levenberg-Marquardt damping schedule (Nielsen-style multiplicative updates).
DAMPING_DECREASE = 0.3
DAMPING_INCREASE = 4.0
DAMPING_MAX = 1e10
DAMPING_MIN = 1e-12
# Gauss-Newton converges quadratically near a solution, so it keeps iterating well past the
# convergence tolerance (to this fraction of it) at little cost, for accurate goals.
POLISH_FACTOR = 1e-6
# Consecutive rejected steps after which a transition is considered stalled.
MAX_REJECTED = 6
# Converged goals from two starts farther apart than this times ``1 + |goal|`` are distinct
# solutions (a goal recovered twice agrees to the solver's precision, far below this).
NON_UNIQUE_RTOL = 1e-5
# Iterations of each start that only looks for another goal of equal fit (near a solution
# Levenberg-Marquardt converges quadratically: a start in another basin gets there in a few).
UNIQUENESS_ITERATIONS = 3
# Goals of at most this width are also reflected one component at a time in the uniqueness
# check (one more short run per component); wider goals only as a whole.
REFLECTED_COMPONENTS = 8
# Keys of the multi-start's draws (distinct from the restarts' and CEM's streams).
_MULTISTART_STREAM = np.uint64(0x4D554C5449535452)


class _Evaluator:
    """Residuals and Jacobians of the forward map on sub-batches, whitened if weighted."""

    def __init__(self, fmap: Any, batch: Batch, Lt: np.ndarray | None) -> None:
        self.fmap = fmap
        self.batch = batch
        self.Lt = Lt

    def _sub(self, rows: np.ndarray | None) -> Batch:
        return self.batch if rows is None else self.batch.take(rows)

    def residual(self, u: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        b = self._sub(rows)
        (y_pred,) = self.fmap.value(b.z, u.T, *b.p)
        r = (y_pred - b.y).T
        return r if self.Lt is None else r @ self.Lt.T

    def residual_and_jacobian(
        self, u: np.ndarray, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        b = self._sub(rows)
        y_pred, J = self.fmap.value_and_jacobian(b.z, u.T, *b.p)
        n, ny, nu = b.n, self.fmap.n_target, self.fmap.n_goal
        r = (y_pred - b.y).T
        Jb = J.reshape(ny, n, nu).transpose(1, 0, 2)
        if self.Lt is not None:
            r = r @ self.Lt.T
            Jb = np.einsum("ij,njk->nik", self.Lt, Jb)
        return r, Jb

    def raw_residual_norm(self, u: np.ndarray) -> np.ndarray:
        (y_pred,) = self.fmap.value(self.batch.z, u.T, *self.batch.p)
        return np.linalg.norm(y_pred - self.batch.y, axis=0)

    @property
    def has_prior(self) -> bool:
        return self.batch.prior is not None

    def prior_cost(self, u: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray | float:
        """``|W (u - g0)|^2`` per row (0 without a prior)."""
        pr = self.batch.prior_residual(u, rows)
        return 0.0 if pr is None else np.sum(pr * pr, axis=1)

    def fit(self, u: np.ndarray, rows: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
        """``(raw residual norm, objective)`` per row from one evaluation."""
        b = self._sub(rows)
        (y_pred,) = self.fmap.value(b.z, u.T, *b.p)
        r = (y_pred - b.y).T
        raw = np.linalg.norm(r, axis=1)
        rw = r if self.Lt is None else r @ self.Lt.T
        return raw, np.sum(rw * rw, axis=1) + self.prior_cost(u, rows)

    def objective(self, u: np.ndarray) -> np.ndarray:
        """The minimised cost ``|L^T r|^2 + |W (u - g0)|^2`` of every row of the batch."""
        r = self.residual(u)
        return np.sum(r * r, axis=1) + self.prior_cost(u)


class _NumericalMethod(InverseMethod):
    """Shared construction: goal bounds and covariance are checked at ``derive_inverse``."""

    def __init__(self, fmap: Any, settings: Any) -> None:
        super().__init__(fmap, settings)
        n_goal, n_target = getattr(fmap, "n_goal", None), getattr(fmap, "n_target", None)
        if isinstance(n_goal, int):
            goal_box(settings.lower, settings.upper, n_goal)
        if isinstance(n_target, int):
            whitener(settings.covariance, n_target)


def _check_common(s: Any) -> None:
    positive_int(s.max_iterations, "max_iterations")
    real(s.tolerance, "tolerance", minimum=0.0)
    if not isinstance(s.init, str) or s.init not in ("auto", "zeros", "target"):
        raise InputError(
            f"init must be 'auto', 'zeros' or 'target' (pass arrays to solve(init=...)), "
            f"got {s.init!r}."
        )


@dataclass(frozen=True)
class CEMSettings(MethodSettings):
    """Settings of the cross-entropy method."""

    samples: int = 50
    """Candidate goals drawn per transition and iteration."""
    elite_fraction: float = 0.2
    """Share of the best candidates the sampling distribution is refitted to."""
    patience: int = 4
    """Iterations without improvement that stop a transition."""
    max_iterations: int = 200
    """Iterations at most."""
    init_std: Any = None
    """Initial standard deviation per goal dimension; default a quarter of the box width
    where bounds are finite, else ``max(1, |init|)``."""
    min_std: float = 1e-9
    """Floor on the sampling standard deviation."""
    lower: Any = None
    """Lower bounds of the goal (scalar or ``(nu,)``); samples are clipped to the box."""
    upper: Any = None
    """Upper bounds of the goal."""
    init: Any = "auto"
    """Initial mean: 'auto', 'zeros', 'target', or ``solve(init=array)``."""
    covariance: Any = None
    """Noise covariance weighting the fit."""
    tolerance: float = 1e-6
    """Residual tolerance for ``converged`` (and early exit), relative to ``1 + |y|``."""
    seed: int = 0
    """Seed of the sampler. Each transition's samples depend only on the seed and its own
    data, so relabelling is reproducible in any chunking."""

    def validate(self) -> None:
        _check_common(self)
        positive_int(self.samples, "samples", minimum=2)
        if real(self.elite_fraction, "elite_fraction", minimum=0.0) > 1:
            raise InputError(f"elite_fraction must be in (0, 1], got {self.elite_fraction!r}.")
        positive_int(self.patience, "patience")
        real(self.min_std, "min_std", minimum=0.0)
        if self.init_std is not None:
            std = as_real_array(self.init_std, "init_std", expected="scalar or vector")
            if std.ndim > 1 or not np.all(np.isfinite(std)) or np.any(std <= 0):
                raise InputError(
                    f"init_std must be a positive finite scalar or vector, got {self.init_std!r}."
                )
        positive_int(self.seed, "seed", minimum=0)


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser, elementwise on ``uint64`` (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = x + _GOLDEN
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def _row_keys(batch: Batch, seed: int) -> np.ndarray:
    """One ``uint64`` key per transition from the seed and the transition's own data.

    CEM's noise is drawn from these keys, so a transition's samples do not depend on
    which other transitions share its batch: relabelling gives the same goals in any
    chunking (and a resumed run the same bits as an uninterrupted one).
    """
    n = batch.n
    keys = _splitmix64(np.full(n, seed, dtype=np.uint64))
    columns = [batch.z.T, batch.y.T, *(b.reshape(b.shape[0], n, -1).transpose(1, 0, 2)
                                       .reshape(n, -1) for b in batch.p)]
    for block in columns:
        bits = np.ascontiguousarray(block, dtype=np.float64).view(np.uint64)
        for j in range(bits.shape[1]):
            keys = _splitmix64(keys ^ bits[:, j])
    return keys


def _keyed_normals(keys: np.ndarray, iteration: int, k: int, nu: int) -> np.ndarray:
    """``(len(keys), k, nu)`` standard normals, a pure function of each key and the
    iteration (counter-based: SplitMix64 streams and the Box-Muller transform)."""
    with np.errstate(over="ignore"):
        counter = (np.uint64(iteration) * np.uint64(2 * k * nu)
                   + np.arange(2 * k * nu, dtype=np.uint64))
        bits = _splitmix64(_splitmix64(keys)[:, None] ^ (counter * _GOLDEN))
    # 53 random bits -> (0, 1]; two uniforms per normal.
    uni = ((bits >> np.uint64(11)).astype(np.float64) + 1.0) / 2.0**53
    u1, u2 = uni[:, 0::2], uni[:, 1::2]
    normal = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
    return normal.reshape(len(keys), k, nu)


# Keys of the restarts' draws: the row keys mixed with a constant, so they are not CEM's.
_RESTART_STREAM = np.uint64(0x5245535441525453)


def _keyed_uniforms(keys: np.ndarray, draw: int, nu: int) -> np.ndarray:
    """``(len(keys), nu)`` uniforms in ``[0, 1)``, a pure function of each key and ``draw``."""
    with np.errstate(over="ignore"):
        counter = np.uint64(draw) * np.uint64(nu) + np.arange(nu, dtype=np.uint64)
        bits = _splitmix64(_splitmix64(keys)[:, None] ^ (counter * _GOLDEN))
    return (bits >> np.uint64(11)).astype(np.float64) / 2.0**53


def run_cem(
    ev: _Evaluator,
    mean0: np.ndarray,
    s: CEMSettings,
    lo: np.ndarray,
    hi: np.ndarray,
    tol: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched CEM from ``mean0``; returns best goals, their costs and iterations."""
    keys = _row_keys(ev.batch, s.seed)
    n, nu = mean0.shape
    k = s.samples
    n_elite = max(1, int(round(s.elite_fraction * k)))
    width = hi - lo
    if s.init_std is not None:
        std0 = np.broadcast_to(np.asarray(s.init_std, dtype=float), (nu,))
        if np.any(~np.isfinite(std0)) or np.any(std0 <= 0):
            raise InputError(f"init_std must be positive and finite, got {s.init_std!r}.")
        std = np.tile(std0, (n, 1))
    else:
        default = np.maximum(1.0, np.abs(mean0))
        std = np.where(np.isfinite(width), width / 4.0, default)
    # Full covariances (through their Cholesky factors): goals of controllers are often
    # correlated (only K u is seen), and a diagonal CEM crawls along such valleys.
    chol = std[:, :, None] * np.eye(nu)
    jitter = s.min_std**2 * np.eye(nu)
    mean = mean0.copy()
    best_u = mean0.copy()
    best_cost = np.sum(ev.residual(mean0) ** 2, axis=1) + ev.prior_cost(mean0)
    stale = np.zeros(n, dtype=int)
    iters = np.zeros(n, dtype=int)
    active = np.flatnonzero(np.sqrt(best_cost) > tol)
    for it in range(1, s.max_iterations + 1):
        if active.size == 0:
            break
        m = active.size
        eps = _keyed_normals(keys[active], it, k, nu)
        cand = mean[active, None, :] + np.einsum("mij,mkj->mki", chol[active], eps)
        cand = np.clip(cand, lo, hi)
        # Keep the incumbent among the candidates so the best never gets worse.
        cand[:, 0, :] = best_u[active]
        rows = np.repeat(active, k)
        sub = ev.batch.take(rows)
        sub_ev = _Evaluator(ev.fmap, sub, ev.Lt)
        flat = cand.reshape(m * k, nu)
        cost = (np.sum(sub_ev.residual(flat) ** 2, axis=1)
                + sub_ev.prior_cost(flat)).reshape(m, k)
        cost = np.where(np.isfinite(cost), cost, np.inf)
        order = np.argsort(cost, axis=1)[:, :n_elite]
        elite = np.take_along_axis(cand, order[:, :, None], axis=1)
        elite_cost = np.take_along_axis(cost, order, axis=1)
        # On a plateau (a saturated controller) the elites are ties and carry no
        # information: keep the distribution instead of collapsing it onto them.
        informative = active[elite_cost[:, -1] - elite_cost[:, 0] > 1e-12 * (1 + elite_cost[:, 0])]
        keep = np.isin(active, informative)
        new_mean = elite.mean(axis=1)
        centred = elite - new_mean[:, None, :]
        cov = np.einsum("mki,mkj->mij", centred, centred) / n_elite + jitter
        # Collinear elites (a valley) leave cov positive semi-definite only up to rounding:
        # a jitter relative to its scale keeps the Cholesky factor defined.
        cov += 1e-12 * (np.einsum("mii->m", cov) / nu)[:, None, None] * np.eye(nu)
        mean[informative] = new_mean[keep]
        chol[informative] = np.linalg.cholesky(cov[keep])
        top = cost[np.arange(m), order[:, 0]]
        improved = top < best_cost[active] * (1 - 1e-12)
        best_cost[active] = np.where(improved, top, best_cost[active])
        best_u[active] = np.where(improved[:, None], elite[:, 0, :], best_u[active])
        stale[active] = np.where(improved, 0, stale[active] + 1)
        iters[active] = it
        done = (stale[active] >= s.patience) | (np.sqrt(best_cost[active]) <= tol[active])
        active = active[~done]
    return best_u, best_cost, iters


class CEM(_NumericalMethod):
    """Cross-entropy method, batched; also the fallback of Gauss-Newton."""

    name = "cem"
    Settings = CEMSettings

    def solve(self, batch: Batch) -> InverseResult:
        s = self.settings
        lo, hi = goal_box(s.lower, s.upper, self.fmap.n_goal)
        ev = _Evaluator(self.fmap, batch, whitener(s.covariance, self.fmap.n_target))
        tol = tolerance_of(batch, s.tolerance)
        u0 = initial_goals(s.init, batch, self.fmap, lo, hi)
        goals, _, iters = run_cem(ev, u0, s, lo, hi, tol)
        residual = ev.raw_residual_norm(goals)
        return finish(self, ev, goals, residual, tol, iterations=iters)


@dataclass(frozen=True)
class GaussNewtonSettings(MethodSettings):
    """Settings of the batched Levenberg-Marquardt inverse."""

    max_iterations: int = 100
    """Iterations at most."""
    tolerance: float = 1e-6
    """A transition is done when its residual is below ``tolerance * (1 + |y|)``."""
    step_tolerance: float = 1e-12
    """Stop a transition when an accepted step is shorter than this times ``1 + |u|``."""
    damping: float = 1e-3
    """Initial Levenberg-Marquardt damping (relative to the Gauss-Newton Hessian diagonal)."""
    lower: Any = None
    """Lower bounds of the goal (scalar or ``(nu,)``); steps are projected onto the box."""
    upper: Any = None
    """Upper bounds of the goal."""
    init: Any = "auto"
    """The first start: 'auto' (the observed target where it has the goal's width in the
    state-only case, else zeros), 'zeros', 'target', or ``solve(init=)`` (an array, or a
    function of the start states); ``multistart`` tries others where it fails."""
    covariance: Any = None
    """Noise covariance of the target, weighting the fit."""
    fallback: str | None = "cem"
    """'cem' runs CEM on transitions Gauss-Newton left unconverged (vanishing gradients of
    saturated controllers); None disables it."""
    cem: CEMSettings | None = None
    """Settings of the fallback; default ``CEMSettings`` with this method's bounds."""
    multistart: str = "unconverged"
    """Where the batched multi-start runs. 'unconverged' (default): transitions the
    first start (``init``) leaves unconverged are solved again, all in one batched
    Levenberg-Marquardt run, from the other starting goals that apply: zeros, the
    observed target where it has the goal's width, the goal box's centre (finite bounds),
    a linear prediction of the goal from the transition's states and target, fitted to
    the batch's converged goals, and ``start_draws`` seeded draws (uniform in the box
    where it is finite, else around the prediction with its error's spread, or around
    zero with the data's scale); each transition keeps the start of least objective, so
    a transition never gets worse. 'all': every transition, which also finds other goals
    of equal fit where the first start converged (``InverseResult.non_unique``), at the
    cost of a solve per start. 'off': the first start only (then ``restarts`` and the
    fallback)."""
    start_draws: int = 4
    """Seeded starting goals per transition in the multi-start, drawn in antithetic pairs
    (``c + d`` and ``c - d`` about the centre ``c``), so goals that differ only in sign
    are both tried."""
    restarts: int = 0
    """Transitions left unconverged from the initial goal are solved again from up to
    this many random goals, drawn uniformly inside the goal box (finite ``lower`` and
    ``upper`` needed), keeping the lowest residual; before the CEM fallback. Saturated
    controllers have flat regions where Gauss-Newton stalls, and a start elsewhere in
    the box often reaches the goal."""
    seed: int = 0
    """Seed of the restarts' draws. Each transition's draws depend only on the seed and
    its own data (as CEM's samples), so results do not depend on the chunking."""

    def validate(self) -> None:
        _check_common(self)
        if not (isinstance(self.multistart, str)
                and self.multistart in ("unconverged", "all", "off")):
            raise InputError(
                f"multistart must be 'unconverged', 'all' or 'off', got {self.multistart!r}."
            )
        positive_int(self.start_draws, "start_draws", minimum=0)
        positive_int(self.restarts, "restarts", minimum=0)
        positive_int(self.seed, "seed", minimum=0)
        real(self.damping, "damping", minimum=0.0)
        real(self.step_tolerance, "step_tolerance", minimum=0.0, strict=False)
        if not (self.fallback is None or (isinstance(self.fallback, str)
                                          and self.fallback == "cem")):
            raise InputError(f"fallback must be 'cem' or None, got {self.fallback!r}.")
        if self.cem is not None and not isinstance(self.cem, CEMSettings):
            raise InputError(
                f"cem must be a CEMSettings instance or None, got {type(self.cem).__name__}; "
                f"pass cem=ohio_opt.inverse.numerical.CEMSettings(...)."
            )
        if self.cem is not None:
            self.cem.validate()


def levenberg_marquardt(
    ev: _Evaluator,
    u0: np.ndarray,
    s: GaussNewtonSettings,
    lo: np.ndarray,
    hi: np.ndarray,
    tol: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched, box-projected Levenberg-Marquardt from ``u0``.

    Returns the goals, the iterations and the (whitened) Jacobians ``(N, ny, nu)`` at the
    returned goals.
    """
    u = u0.copy()
    n, nu = u.shape
    r, J = ev.residual_and_jacobian(u)
    cost = np.sum(r * r, axis=1) + ev.prior_cost(u)
    # A prior |W (u - g0)|^2 adds the rows W (u - g0) to the residual and W to the Jacobian.
    Wp = ev.batch.prior_weight if ev.has_prior else None
    WtW = None if Wp is None else Wp.T @ Wp
    lam = np.full(n, s.damping)
    iters = np.zeros(n, dtype=int)
    rejected = np.zeros(n, dtype=int)
    stop = POLISH_FACTOR * tol
    active = np.flatnonzero(~(np.sqrt(cost) <= stop))
    eye = np.eye(nu)
    for it in range(1, s.max_iterations + 1):
        if active.size == 0:
            break
        Ja, ra = J[active], r[active]
        H = np.swapaxes(Ja, 1, 2) @ Ja  # J^T J (a stacked product: faster than einsum)
        g = np.einsum("nji,nj->ni", Ja, ra)
        if Wp is not None and WtW is not None:
            pr = ev.batch.prior_residual(u[active], active)
            H = H + WtW
            g = g + pr @ Wp
        diag = np.einsum("nii->ni", H)
        scale = np.maximum(diag, 1e-9 * np.maximum(diag.max(axis=1, keepdims=True), 1.0))
        Hd = H + lam[active, None, None] * scale[:, :, None] * eye
        step = -np.linalg.solve(Hd, g[:, :, None])[:, :, 0]
        u_try = np.clip(u[active] + step, lo, hi)
        r_try, J_try = ev.residual_and_jacobian(u_try, active)
        cost_try = np.sum(r_try * r_try, axis=1) + ev.prior_cost(u_try, active)
        accept = np.isfinite(cost_try) & (cost_try < cost[active])
        acc = active[accept]
        moved = np.linalg.norm(u_try[accept] - u[acc], axis=1)
        u[acc] = u_try[accept]
        r[acc], J[acc], cost[acc] = r_try[accept], J_try[accept], cost_try[accept]
        lam[active] = np.where(
            accept,
            np.maximum(lam[active] * DAMPING_DECREASE, DAMPING_MIN),
            lam[active] * DAMPING_INCREASE,
        )
        rejected[active] = np.where(accept, 0, rejected[active] + 1)
        iters[active] = it
        done = np.zeros(active.size, dtype=bool)
        done[accept] = moved <= s.step_tolerance * (1 + np.linalg.norm(u[acc], axis=1))
        done |= np.sqrt(cost[active]) <= stop[active]
        done |= lam[active] >= DAMPING_MAX
        done |= rejected[active] >= MAX_REJECTED
        # A zero gradient means a stationary point (or a saturated controller): stop.
        done |= np.linalg.norm(g, axis=1) <= 1e-14 * (1 + cost[active])
        active = active[~done]
    return u, iters, J


def finish(
    method: InverseMethod,
    ev: _Evaluator,
    goals: np.ndarray,
    residual: np.ndarray,
    tol: np.ndarray,
    *,
    iterations: np.ndarray,
    fallback_used: np.ndarray | None = None,
    J: np.ndarray | None = None,
    non_unique: np.ndarray | None = None,
) -> InverseResult:
    """The ``InverseResult`` of a numerical method: rank, convergence and uncertainty from
    the (whitened) Jacobian at ``goals`` (evaluated here unless given)."""
    n, nu, ny = goals.shape[0], goals.shape[1], ev.fmap.n_target
    if n == 0:
        r_w, J = np.zeros((0, ny)), np.zeros((0, ny, nu))
    elif J is None:
        r_w, J = ev.residual_and_jacobian(goals)
    else:
        r_w = ev.residual(goals)
    rank = jacobian_rank(J)
    converged = settled(ev, goals, J, r_w, residual, tol, rank, method.settings.tolerance)
    # The noise is pooled over the converged rows: a failed row's residual is not noise.
    uncertainty = goal_uncertainty(ev.batch, J, residual, ev.Lt is not None,
                                   pool=converged if converged.any() else None)
    res = method.result(goals, residual, converged, iterations=iterations,
                        fallback_used=fallback_used, rank=rank, uncertainty=uncertainty)
    return res if non_unique is None else dataclasses.replace(res, non_unique=non_unique)


def settled(ev: _Evaluator, u: np.ndarray, J: np.ndarray, r_w: np.ndarray,
            residual: np.ndarray, tol: np.ndarray, rank: np.ndarray,
            tolerance: float) -> np.ndarray:
    """``InverseResult.converged``: the goal fits, solves the problem under a prior, or (no
    prior) is a stationary point of a fit whose residual noise keeps above zero."""
    ok = prior_converged(ev.batch, u, J, r_w, residual, tol, rank)
    if ev.has_prior or u.shape[0] == 0:
        return ok
    return ok | (stationary_converged(J, r_w, ok, rank, tolerance)
                 & np.isfinite(u).all(axis=1))


def prior_ok(ev: _Evaluator, u: np.ndarray, J: np.ndarray, residual: np.ndarray,
             tol: np.ndarray) -> np.ndarray:
    """Rows that need no restart or fallback: they fit (or, under a prior, solve the
    regularised problem); a stationary noisy fit still gets them (the old rule)."""
    if not ev.has_prior:
        return residual <= tol
    r_w = ev.residual(u)
    return prior_converged(ev.batch, u, J, r_w, residual, tol, jacobian_rank(J))


def _fixed_starts(batch: Batch, fmap: Any, rows: np.ndarray, nu: int, lo: np.ndarray,
                  hi: np.ndarray) -> list[np.ndarray]:
    """The multi-start's deterministic candidates for ``rows``, each ``(m, nu)``, from each
    transition's own data (so no goal depends on the batch it is solved in): zeros, the
    target where it has the goal's width, the leading ``nu`` components of the start state
    and of the target where they are wider (goals are often positions or a sub-state:
    a start at the controller's own state), the state padded with zeros where the goal is
    wider, and the box's centre (finite bounds)."""
    m = rows.size
    cands = [np.zeros((m, nu))]
    y = batch.y[:, rows].T
    if fmap.n_target == nu:
        cands.append(y)
    if fmap.n_state > nu:
        cands.append(batch.z[:nu, rows].T)
        if fmap.case == "state":
            cands.append(y[:, :nu])
    elif 0 < fmap.n_state < nu:
        # A goal wider than the state (an offset, a gain beside a position): the state in
        # its leading components, zeros after.
        padded = np.zeros((m, nu))
        padded[:, : fmap.n_state] = batch.z[: fmap.n_state, rows].T
        cands.append(padded)
    centre, _, bounded = _box_frame(lo, hi)
    if bounded.all():
        cands.append(np.broadcast_to(centre, (m, nu)))
    return cands


def _box_frame(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre and half-width of the box (0 where a bound is infinite), and where it is
    finite."""
    bounded = np.isfinite(lo) & np.isfinite(hi)
    lo0, hi0 = np.where(bounded, lo, 0.0), np.where(bounded, hi, 0.0)
    return lo0 / 2.0 + hi0 / 2.0, hi0 / 2.0 - lo0 / 2.0, bounded


def _drawn_starts(batch: Batch, s: GaussNewtonSettings, rows: np.ndarray, nu: int,
                  lo: np.ndarray, hi: np.ndarray, pairs: range) -> list[np.ndarray]:
    """Seeded antithetic draws ``c + d``, ``c - d`` for ``rows`` (pairs ``pairs`` of each
    row's stream, keyed to its data): uniform in the box where it is finite, elsewhere
    uniform about zero with the transition's own data scale (``1 +`` the root mean square
    of its states and target)."""
    m = rows.size
    data = np.vstack([batch.z[:, rows], batch.y[:, rows]])
    scale = 1.0 + np.sqrt(np.mean(data * data, axis=0))
    box_centre, box_half, bounded = _box_frame(lo, hi)
    centre = np.broadcast_to(box_centre, (m, nu))
    half = np.where(bounded, box_half, scale[:, None])
    keys = _splitmix64(_row_keys(batch.take(rows), s.seed) ^ _MULTISTART_STREAM)
    cands = []
    for pair in pairs:
        d = half * (2.0 * _keyed_uniforms(keys, pair, nu) - 1.0)
        cands.extend([centre + d, centre - d])
    return cands


def _stack(cands: list[np.ndarray], u_first: np.ndarray, rows: np.ndarray, lo: np.ndarray,
           hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(m, C, nu)`` starts clipped to the box and the ``(m, C)`` mask of those to run (a
    start equal to the first one is not run again)."""
    starts = np.clip(np.stack(cands, axis=1), lo, hi)
    run = np.isfinite(starts).all(axis=2) & np.any(starts != u_first[rows, None, :], axis=2)
    return starts, run


def _multistart(ev: _Evaluator, s: GaussNewtonSettings, u: np.ndarray, u_first: np.ndarray,
                iters: np.ndarray, J: np.ndarray, residual: np.ndarray, done: np.ndarray,
                lo: np.ndarray, hi: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """The batched multi-start (``GaussNewtonSettings.multistart``), in place; returns
    ``non_unique`` ``(N,)``.

    1. Rows not ``done``: Levenberg-Marquardt from the deterministic candidate of least
       objective (``_fixed_starts``, screened by one evaluation) among those whose
       Jacobian has full rank (among those where it is nonzero, if none has).
    2. Rows still unconverged: from ``start_draws`` draws, all in one batched run; draws
       that reach different goals of equal fit mark the row ``non_unique``.
    ``GaussNewton.solve`` then checks the rows solved by any later start (after restarts
    and CEM; with ``multistart="all"`` every solved row) with ``_reflected_check``.
    Each step keeps, per row, the goal of least objective. Every candidate comes from the
    row's own data and seed, so a row's goal does not depend on the batch.
    """
    n, nu = u.shape
    non_unique = np.zeros(n, dtype=bool)
    if s.multistart == "off":
        return non_unique
    batch = ev.batch
    fail = np.flatnonzero(~done)
    known = done
    if fail.size:
        starts, run = _stack(_fixed_starts(batch, ev.fmap, fail, nu, lo, hi), u_first, fail,
                             lo, hi)
        pos, cand = np.nonzero(run)
        if pos.size:
            # Screened by the objective where the Jacobian is finite and nonzero: from a
            # start without one (a kink, a saturation) Levenberg-Marquardt cannot move.
            sub = _Evaluator(ev.fmap, batch.take(fail[pos]), ev.Lt)
            r0, J0 = sub.residual_and_jacobian(starts[pos, cand])
            obj0 = np.sum(r0 * r0, axis=1) + sub.prior_cost(starts[pos, cand])
            movable = np.isfinite(J0).all(axis=(1, 2)) & np.any(J0 != 0, axis=(1, 2))
            screen = np.full(run.shape, np.inf)
            screen[pos, cand] = np.where(np.isfinite(obj0) & movable, obj0, np.inf)
            # A start whose Jacobian has full rank first: from one where a component's
            # column vanishes (a square at zero, a saturated channel) that component never
            # moves, however small the objective there.
            ranked = np.full(run.shape, np.inf)
            ranked[pos, cand] = np.where(_full_rank(J0)[0], screen[pos, cand], np.inf)
            any_ranked = np.isfinite(ranked).any(axis=1)
            screen = np.where(any_ranked[:, None], ranked, screen)
            pick = np.argmin(screen, axis=1)
            ok = np.isfinite(screen[np.arange(fail.size), pick])
            _run_starts(ev, s, u, iters, J, residual, fail[ok],
                        starts[np.flatnonzero(ok), pick[ok]][:, None, :],
                        np.ones((int(ok.sum()), 1), dtype=bool), lo, hi, tol)
        known = prior_ok(ev, u, J, residual, tol)
    rest = fail[~known[fail]]
    if rest.size and s.start_draws:
        cands = _drawn_starts(batch, s, rest, nu, lo, hi,
                              range((s.start_draws + 1) // 2))[: s.start_draws]
        starts, run = _stack(cands, u_first, rest, lo, hi)
        non_unique[rest] = _run_starts(ev, s, u, iters, J, residual, rest, starts, run,
                                       lo, hi, tol)
        known = prior_ok(ev, u, J, residual, tol)
    return non_unique


def _reflected_check(ev: _Evaluator, s: GaussNewtonSettings, u: np.ndarray,
                     iters: np.ndarray, J: np.ndarray, residual: np.ndarray,
                     rows: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: np.ndarray
                     ) -> np.ndarray:
    """Whether each of ``rows`` (converged) has another goal of equal fit: its goal
    reflected through the draws' centre, whole and (for up to ``REFLECTED_COMPONENTS``
    components) one component at a time, a few iterations each, in one batched run. A goal
    the controller sees only through an even function (a square, a cosine) is found again
    in sign, also where reflecting the other components would start them where the
    controller saturates. Keeps the goal of least objective (in place)."""
    if rows.size == 0:
        return np.zeros(0, dtype=bool)
    nu = u.shape[1]
    centre, _, _ = _box_frame(lo, hi)
    mirrored = 2.0 * centre - u[rows]
    cands = [mirrored]
    if 1 < nu <= REFLECTED_COMPONENTS:
        for k in range(nu):
            one = u[rows].copy()
            one[:, k] = mirrored[:, k]
            cands.append(one)
    starts, run = _stack(cands, u, rows, lo, hi)
    quick = dataclasses.replace(s, max_iterations=min(s.max_iterations,
                                                       UNIQUENESS_ITERATIONS))
    return _run_starts(ev, quick, u, iters, J, residual, rows, starts, run, lo, hi, tol)


def _run_starts(ev: _Evaluator, s: GaussNewtonSettings, u: np.ndarray, iters: np.ndarray,
                J: np.ndarray, residual: np.ndarray, rows: np.ndarray, starts: np.ndarray,
                run: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: np.ndarray
                ) -> np.ndarray:
    """Levenberg-Marquardt from the ``starts`` ``(m, C, nu)`` of ``rows`` where ``run``,
    all in one batched run; each row keeps the goal of least objective (in place).
    Returns, per row, whether two of its goals (the current one among them) fit equally
    well yet lie apart: farther than ``NON_UNIQUE_RTOL * (1 + |goal|)`` and than ten times
    the distance the tolerance leaves (``tol / sigma_min(J)``), both at full rank."""
    nu = u.shape[1]
    batch = ev.batch
    pos, cand = np.nonzero(run)
    if pos.size == 0:
        return np.zeros(rows.size, dtype=bool)
    m, n_cand = run.shape
    sub_ev = _Evaluator(ev.fmap, batch.take(rows[pos]), ev.Lt)
    u_c, it_c, J_c = levenberg_marquardt(sub_ev, starts[pos, cand], s, lo, hi, tol[rows[pos]])
    res_c, obj_c = sub_ev.fit(u_c)
    obj_c = np.where(np.isfinite(obj_c) & np.isfinite(u_c).all(axis=1), obj_c, np.inf)
    np.add.at(iters, rows[pos], it_c)
    # Column 0 is the goal the row has; the others are the candidates'.
    obj = np.full((m, n_cand + 1), np.inf)
    cur = (residual[rows] ** 2 if ev.Lt is None and not ev.has_prior
           else ev.fit(u[rows], rows)[1])
    obj[:, 0] = np.where(np.isfinite(cur), cur, np.inf)
    obj[pos, cand + 1] = obj_c
    goals = np.full((m, n_cand + 1, nu), np.nan)
    goals[:, 0] = u[rows]
    goals[pos, cand + 1] = u_c
    fits = np.zeros((m, n_cand + 1), dtype=bool)
    fits[:, 0] = residual[rows] <= tol[rows]
    fits[pos, cand + 1] = res_c <= tol[rows[pos]]
    smallest = np.zeros((m, n_cand + 1))
    full = np.zeros((m, n_cand + 1), dtype=bool)
    full[:, 0], smallest[:, 0] = _full_rank(J[rows])
    full[pos, cand + 1], smallest[pos, cand + 1] = _full_rank(J_c)
    best = np.argmin(obj, axis=1)
    at = np.arange(m)
    take = np.flatnonzero((best > 0) & (obj[at, best] < obj[:, 0]))
    if take.size:
        flat = np.full((m, n_cand + 1), -1)
        flat[pos, cand + 1] = np.arange(pos.size)
        src = flat[take, best[take]]
        idx = rows[take]
        u[idx], J[idx], residual[idx] = u_c[src], J_c[src], res_c[src]
    # Goals of equal fit: each within the tolerance, or (noisy) of the best objective.
    b_obj = obj[at, best]
    equal = (fits | (obj <= b_obj[:, None] * (1 + 1e-6))) & full & np.isfinite(obj)
    b_goal = goals[at, best]
    gap = np.linalg.norm(goals - b_goal[:, None, :], axis=2)
    with np.errstate(divide="ignore"):
        slack = 10.0 * tol[rows] / smallest[at, best]
    apart = gap > np.maximum(NON_UNIQUE_RTOL * (1.0 + np.linalg.norm(b_goal, axis=1)),
                             slack)[:, None]
    return np.any(equal & apart, axis=1) & equal[at, best]


def _full_rank(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whether each ``(ny, nu)`` Jacobian has rank ``nu`` (``jacobian_rank``'s rule), and
    its smallest singular value (0 where non-finite)."""
    n, ny, nu = J.shape
    full, smallest = np.zeros(n, dtype=bool), np.zeros(n)
    ok = np.isfinite(J).all(axis=(1, 2))
    if ok.any() and ny >= nu > 0:
        sv = np.linalg.svd(J[ok], compute_uv=False)
        smallest[ok] = sv[:, -1]
        full[ok] = (sv[:, -1] > RANK_RTOL * sv[:, 0]) & (sv[:, 0] > 0)
    return full, smallest


class GaussNewton(_NumericalMethod):
    """Batched, box-projected Levenberg-Marquardt with a multi-start, restarts and a CEM
    fallback.

    The first start is ``init``; transitions it leaves unconverged (typically stuck where
    a saturating controller's Jacobian vanishes, or wandered off along a flat direction)
    are solved again from the multi-start's candidate goals in one batched run
    (``GaussNewtonSettings.multistart``), then from ``restarts`` random goals in the box
    (seeded per transition), then handed to CEM, whose answer Gauss-Newton polishes.
    Each stage keeps, per transition, the goal of least objective found so far (the fit,
    plus the prior's term under a prior), so no stage makes a goal worse. Starts that
    reach different goals of equal fit mark the transition ``non_unique``.
    """

    name = "gauss_newton"
    Settings = GaussNewtonSettings
    auto = True

    def __init__(self, fmap: Any, settings: Any) -> None:
        super().__init__(fmap, settings)
        n_goal = getattr(fmap, "n_goal", None)
        if settings.restarts and isinstance(n_goal, int):
            lo, hi = goal_box(settings.lower, settings.upper, n_goal)
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                raise InputError(
                    f"restarts={settings.restarts} draws starting goals inside the goal box; "
                    f"give finite lower= and upper= bounds for every goal dimension (or "
                    f"restarts=0)."
                )

    def _restart(
        self,
        batch: Batch,
        ev: _Evaluator,
        u: np.ndarray,
        iters: np.ndarray,
        J: np.ndarray,
        residual: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
        tol: np.ndarray,
    ) -> None:
        """Seeded random restarts of the unconverged rows, in place (least objective kept)."""
        s = self.settings
        if not s.restarts:
            return
        failed = np.flatnonzero(~prior_ok(ev, u, J, residual, tol))
        if failed.size == 0:
            return
        keys = _splitmix64(_row_keys(batch, s.seed) ^ _RESTART_STREAM)
        for attempt in range(s.restarts):
            if failed.size == 0:
                break
            u0 = lo + (hi - lo) * _keyed_uniforms(keys[failed], attempt, u.shape[1])
            sub_ev = _Evaluator(ev.fmap, batch.take(failed), ev.Lt)
            u_r, it_r, J_r = levenberg_marquardt(sub_ev, u0, s, lo, hi, tol[failed])
            res_r = sub_ev.raw_residual_norm(u_r)
            better = _better(sub_ev, u_r, u[failed])
            idx = failed[better]
            u[idx], J[idx], residual[idx] = u_r[better], J_r[better], res_r[better]
            iters[failed] += it_r
            sub = _Evaluator(ev.fmap, batch.take(failed), ev.Lt)
            failed = failed[~prior_ok(sub, u[failed], J[failed], residual[failed],
                                      tol[failed])]

    def solve(self, batch: Batch) -> InverseResult:
        s = self.settings
        fmap = self.fmap
        lo, hi = goal_box(s.lower, s.upper, fmap.n_goal)
        Lt = whitener(s.covariance, fmap.n_target)
        ev = _Evaluator(fmap, batch, Lt)
        tol = tolerance_of(batch, s.tolerance)
        u0 = initial_goals(s.init, batch, fmap, lo, hi)
        u, iters, J = levenberg_marquardt(ev, u0, s, lo, hi, tol)
        residual = ev.raw_residual_norm(u)
        done = prior_ok(ev, u, J, residual, tol)
        non_unique = _multistart(ev, s, u, u0, iters, J, residual, done, lo, hi, tol)
        self._restart(batch, ev, u, iters, J, residual, lo, hi, tol)
        fallback_used = np.zeros(batch.n, dtype=bool)
        failed = (np.flatnonzero(~prior_ok(ev, u, J, residual, tol)) if s.fallback == "cem"
                  else np.zeros(0, dtype=int))
        if s.fallback == "cem" and failed.size:
            cem_s = s.cem or CEMSettings(lower=s.lower, upper=s.upper, tolerance=s.tolerance)
            sub_ev = _Evaluator(fmap, batch.take(failed), Lt)
            u_cem, _, it_cem = run_cem(sub_ev, u[failed], cem_s, lo, hi, tol[failed])
            u_pol, it_pol, J_pol = levenberg_marquardt(sub_ev, u_cem, s, lo, hi, tol[failed])
            res_pol = sub_ev.raw_residual_norm(u_pol)
            better = _better(sub_ev, u_pol, u[failed])
            idx = failed[better]
            u[idx] = u_pol[better]
            J[idx] = J_pol[better]
            residual[idx] = res_pol[better]
            iters[failed] += it_cem + it_pol
            fallback_used[idx] = True
        if s.multistart != "off":
            # Rows solved by any later start (with multistart="all": every solved row) are
            # checked for another goal of equal fit.
            solved = prior_ok(ev, u, J, residual, tol)
            check = np.flatnonzero(solved if s.multistart == "all" else solved & ~done)
            non_unique[check] |= _reflected_check(ev, s, u, iters, J, residual, check, lo,
                                                  hi, tol)
        # The Jacobian Levenberg-Marquardt last evaluated is the one at the goals.
        return finish(self, ev, u, residual, tol, iterations=iters,
                      fallback_used=fallback_used, J=J, non_unique=non_unique)


def _better(ev: _Evaluator, u_new: np.ndarray, u_old: np.ndarray) -> np.ndarray:
    """Rows where ``u_new`` has a lower objective than ``u_old`` (the fit, plus the prior's
    term under a prior): what every stage compares, so none makes a goal worse."""
    new, old = ev.objective(u_new), ev.objective(u_old)
    return np.isfinite(new) & ~(new >= old)


@dataclass(frozen=True)
class AdamSettings(AdamFields):
    """Settings of the batched Adam inverse (the paper's per-transition recipe): Adam's
    (``AdamFields``), more steps, and goal bounds."""

    max_iterations: int = 10_000
    """Steps at most."""
    lower: Any = None
    """Lower bounds of the goal; iterates are clipped to the box."""
    upper: Any = None
    """Upper bounds of the goal."""


class Adam(_NumericalMethod):
    """Batched Adam on the mean squared target error, each transition stopping early."""

    name = "adam"
    Settings = AdamSettings

    def solve(self, batch: Batch) -> InverseResult:
        s = self.settings
        fmap = self.fmap
        lo, hi = goal_box(s.lower, s.upper, fmap.n_goal)
        ev = _Evaluator(fmap, batch, whitener(s.covariance, fmap.n_target))
        ny = fmap.n_target

        def grad_and_loss(u: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            r, J = ev.residual_and_jacobian(u, rows)
            loss = np.sum(r * r, axis=1) / ny
            grad = 2.0 / ny * np.einsum("nji,nj->ni", J, r)
            pr = batch.prior_residual(u, rows)
            if pr is not None and batch.prior_weight is not None:
                loss = loss + np.sum(pr * pr, axis=1) / ny
                grad = grad + 2.0 / ny * pr @ batch.prior_weight
            return grad, loss

        u0 = initial_goals(s.init, batch, fmap, lo, hi)
        goals, iters = batched_adam(grad_and_loss, u0, s, lo, hi)
        residual = ev.raw_residual_norm(goals)
        tol = tolerance_of(batch, s.tolerance)
        return finish(self, ev, goals, residual, tol, iterations=iters)
