"""The contract every inverse method shares, and the result it returns.

In the spirit of cvxpy's reductions, a method says whether it ``applies_to`` a forward
map (and if not, why), is built once from the map and its settings, and then ``solve``s
validated batches. ``derive_inverse`` picks a method and wraps it in ``Inverse``.
"""

from __future__ import annotations

import dataclasses
import difflib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .._batch import as_real_array
from ..errors import InputError

__all__ = [
    "InverseResult",
    "InverseMethod",
    "Batch",
    "MethodSettings",
    "NOISE_OUTLIER_RATIO",
    "RANK_RTOL",
    "goal_box",
    "goal_uncertainty",
    "initial_goals",
    "jacobian_rank",
    "lp_auxiliary_rank",
    "lp_tight_rank",
    "prior_converged",
    "prior_terms",
    "stationary_converged",
    "tight_constraint_rank",
    "whitener",
]


# Singular values of the goal Jacobian at or below this fraction of its largest one count
# as zero when the numerical rank is taken (``InverseResult.rank``).
RANK_RTOL = 1e-10


@dataclass(frozen=True, repr=False)
class InverseResult:
    """Recovered goals of a batch of transitions.

    Attributes
    ----------
    goals : (N, nu) ndarray
        The recovered goal of each transition.
    residual : (N,) ndarray
        Euclidean norm of the mismatch between what the controller produces under the
        recovered goal and what was observed (the next state, or the stacked actions).
    converged : (N,) bool ndarray
        True where the goal solves the inverse problem: the residual is within the
        method's tolerance (``tolerance * (1 + |target|)``), i.e. the goal reproduces the
        observation, or, where noise keeps the residual from reaching zero (more targets
        than the rank, no prior), the goal is a stationary point of the fit consistent
        with the batch's noise: the gradient ``|J^T L^T r|`` is within ``tolerance`` times
        ``|J|_F |L^T r|`` (the iteration stopped on a short step or on a minimum it could
        not improve), the Jacobian does not vanish (``rank > 0``), and ``|L^T r|^2 /
        (n_target - rank)`` is at most ``NOISE_OUTLIER_RATIO`` (25) times its median over
        the batch's solutions (the rows that fit and the full-rank stationary ones): a row
        far above the batch's noise level is a wrong local minimum, not noise, and in a
        batch that mostly fits exactly no residual passes as noise. Under
        a prior (``solve(..., prior=)``) a goal that trades some data fit for closeness to
        the prior also counts as converged when it solves the regularised problem: the
        gradient of ``|L^T r|^2 + |W (g - g0)|^2`` is within ``tolerance * (1 + |target|)
        * (|J|_F + |W|_F)`` and the data move the target at all there (``rank > 0``: a
        goal where the controller saturates and only the prior acts is not a solution).
        For ``dual_lp`` it stays the optimality certificate of the observed action.
    iterations : (N,) int ndarray
        Iterations the method spent on each transition (0 for closed forms).
    method : str
        The method that produced the goals; with a fallback, transitions the fallback
        improved are counted in ``fallback_used``.
    fallback_used : (N,) bool ndarray
        True where a fallback method (CEM) supplied the goal.
    rank : (N,) int ndarray
        Numerical rank of the Jacobian of the target with respect to the goal at the
        recovered goal: the number of its singular values above ``RANK_RTOL`` (1e-10)
        times the largest one (0 where the Jacobian vanishes). Below ``n_goal`` the data
        do not determine every goal component (an ``IdentifiabilityWarning`` says so): for
        the analytic methods the goal is the least-norm one in the free directions, for
        the iterative ones it keeps its starting value there (under an isotropic prior
        both take the prior's value there). The rank describes the data alone, with or
        without a prior. For ``dual_lp`` it is the
        rank of the goal's effect on the constraints tight at the observed action (with
        auxiliaries, less the directions that the unobserved auxiliaries absorb, see
        ``lp_auxiliary_rank``). -1
        means "not computed" (the default when a result is built without it).
    goal_std : (N, nu) ndarray or None
        Laplace (Gauss-Newton) standard deviation of each goal component: the square root
        of the diagonal of ``sigma^2 (J^T J + W^T W)^{-1}``, with ``J`` the (whitened)
        Jacobian of the target with respect to the goal at the recovered goal and ``W``
        the prior weight (zero without a prior; a ``ridge`` counts as ``sqrt(ridge) I``).
        ``inf`` in directions neither the data nor a prior determine; NaN where the noise
        variance cannot be estimated (see ``noise_variance``). None for ``dual_lp``, which
        has no Jacobian.
    goal_covariance : (N, nu, nu) ndarray or None
        The full covariance ``sigma^2 (J^T J + W^T W)^{-1}``, only when asked for
        (``solve(..., return_covariance=True)``); undetermined components have ``inf`` on
        the diagonal and zeros elsewhere in their row and column.
    noise_variance : (N,) ndarray or None
        The ``sigma^2`` used for each transition: the one given to ``solve``, else 1 when
        the method's ``covariance`` setting specifies the target noise, else the pooled
        estimate ``sum |residual|^2 / sum residual_dof`` over the batch's converged
        transitions (over all finite ones where none converged): a goal that did not
        converge has a residual that measures the solver's failure, not the noise (NaN
        where the data leave no degrees of freedom, for instance as many targets as goal
        components and no prior: then pass ``noise_variance=``).
    residual_dof : (N,) ndarray or None
        Residual degrees of freedom of each transition, ``n_target - tr(J (J^T J +
        W^T W)^{-1} J^T)`` (the effective number of parameters subtracted), which the
        pooled noise estimate divides by.
    goal_range : (N, nu, 2) ndarray or None
        Where the inverse is set-valued (a constraint of the controller is active, or the
        goal enters only through a saturating map), the interval ``[lo, hi]`` of each goal
        component over which, the other components held at the recovered goal, the
        controller still reproduces the observation: ``lo == hi == goal`` where the
        component is determined, infinite ends where nothing bounds it. None where the
        method does not compute it (NaN rows: not computed for that transition).
    non_unique : (N,) bool ndarray
        True where distinct starting goals reached different goals of equal fit (within
        the tolerance): the inverse has several isolated solutions there and the one
        returned is one of them (a prior is the way to choose). Gauss-Newton (and
        ``kkt``) examine the transitions their multi-start runs on: those the first start
        leaves unconverged by default, every transition with ``multistart="all"``.
    """

    goals: np.ndarray
    residual: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    method: str
    fallback_used: np.ndarray
    rank: np.ndarray | None = None
    goal_std: np.ndarray | None = None
    goal_covariance: np.ndarray | None = None
    noise_variance: np.ndarray | None = None
    residual_dof: np.ndarray | None = None
    goal_range: np.ndarray | None = None
    non_unique: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = int(np.shape(self.goals)[0])
        if self.non_unique is None:
            object.__setattr__(self, "non_unique", np.zeros(n, dtype=bool))
        else:
            nu_ = np.asarray(self.non_unique, dtype=bool)
            object.__setattr__(self, "non_unique", np.broadcast_to(nu_, (n,)).copy())
        if self.rank is None:
            object.__setattr__(self, "rank", np.full(n, -1, dtype=int))
        else:
            r = np.asarray(self.rank, dtype=int)
            object.__setattr__(self, "rank", np.broadcast_to(r, (n,)).copy())

    def __len__(self) -> int:
        return int(self.goals.shape[0])

    @property
    def success_rate(self) -> float:
        """Share of transitions whose goal reproduces the observation."""
        return float(np.mean(self.converged)) if len(self) else 1.0

    @property
    def determined(self) -> np.ndarray:
        """``(N,)`` bool: the goal reproduces the observation and is the only one that does.

        True where the transition converged, the Jacobian has full rank (or the rank was
        not computed), no other start found a different goal of equal fit
        (``non_unique``) and, where ``goal_range`` is computed, every component's interval
        has zero width. A goal that is not determined is still a valid explanation of the
        data; a prior picks among the alternatives.
        """
        nu = int(np.shape(self.goals)[1]) if np.ndim(self.goals) == 2 else 0
        r = np.asarray(self.rank)
        ok = np.asarray(self.converged, dtype=bool) & ((r < 0) | (r >= nu))
        ok &= ~np.asarray(self.non_unique, dtype=bool)
        if self.goal_range is not None:
            width = self.goal_range[..., 1] - self.goal_range[..., 0]
            scale = 1.0 + np.abs(np.nan_to_num(self.goals))
            ok &= ~np.any(np.nan_to_num(width, nan=0.0) > 1e-6 * scale, axis=1)
        return ok

    @property
    def n_rank_deficient(self) -> int:
        """Transitions whose goal the data do not fully determine (``0 <= rank < n_goal``)."""
        nu = int(np.shape(self.goals)[1]) if np.ndim(self.goals) == 2 else 0
        r = np.asarray(self.rank)
        return int(np.sum((r >= 0) & (r < nu)))

    def __repr__(self) -> str:
        n = len(self)
        res = np.asarray(self.residual, dtype=float)
        finite = res[np.isfinite(res)]
        if n == 0:
            stats = "residual: none"
        elif finite.size:
            stats = (f"residual max {float(res.max()):.3g}, median "
                     f"{float(np.median(res)):.3g}")
        else:
            stats = "residual: all non-finite"
        r = np.asarray(self.rank)
        rank = ("rank not computed" if n and np.all(r < 0)
                else f"rank-deficient {self.n_rank_deficient}")
        return (
            f"InverseResult(N={n}, method={self.method!r}, converged "
            f"{int(np.sum(self.converged))}/{n}, {stats}, {rank})"
        )


def jacobian_rank(J: np.ndarray) -> np.ndarray:
    """Numerical rank of each ``(ny, nu)`` Jacobian in ``J`` of shape ``(N, ny, nu)``.

    Counts the singular values above ``RANK_RTOL`` times the largest of the same
    matrix (non-finite Jacobians give -1, "not computed").
    """
    J = np.asarray(J, dtype=float)
    n = J.shape[0]
    out = np.full(n, -1, dtype=int)
    if n == 0:
        return out
    if min(J.shape[1], J.shape[2]) == 0:
        out[:] = 0
        return out
    ok = np.isfinite(J).all(axis=(1, 2))
    if ok.any():
        sv = np.linalg.svd(J[ok], compute_uv=False)
        top = sv[:, :1]
        out[ok] = np.sum(sv > RANK_RTOL * top, axis=1) * (top[:, 0] > 0)
    return out


# A stationary goal whose squared residual per degree of freedom is above this multiple of
# the batch's median (over full-rank solutions) is a wrong local minimum, not noise: for one
# degree of freedom a chi-square beyond 25 medians (11.4 sigma^2) has probability 7e-4.
NOISE_OUTLIER_RATIO = 25.0


def stationary_converged(
    J: np.ndarray,
    r_w: np.ndarray,
    fit: np.ndarray,
    rank: np.ndarray,
    tolerance: float,
) -> np.ndarray:
    """Rows that solve the least-squares fit although noise keeps the residual above zero.

    ``J`` ``(N or 1, ny, nu)`` and ``r_w`` ``(N, ny)`` are the whitened Jacobian and
    residual at the goals, ``fit`` the rows whose residual is within the tolerance and
    ``rank`` the Jacobian's rank. A row is stationary when ``|J^T r| <= tolerance * |J|_F
    |r|`` with ``0 < rank < ny`` (residual degrees of freedom left for noise); it counts
    when ``|r|^2 / (ny - rank)`` is at most ``NOISE_OUTLIER_RATIO`` times the median of
    ``|r|^2 / max(ny - rank, 1)`` over the rows that fit and the full-rank stationary ones
    (over the stationary ones where there are none; see ``InverseResult.converged``).
    """
    n = int(r_w.shape[0])
    out = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    J = np.broadcast_to(np.asarray(J, dtype=float), (n, *np.shape(J)[1:]))
    ny, nu = J.shape[1], J.shape[2]
    rank = np.asarray(rank)
    with np.errstate(invalid="ignore", over="ignore"):
        grad = np.linalg.norm(np.einsum("nji,nj->ni", J, r_w), axis=1)
        jn = np.linalg.norm(J.reshape(n, -1), axis=1)
        rn = np.linalg.norm(r_w, axis=1)
        dof = ny - rank
        finite = np.isfinite(grad) & np.isfinite(jn) & np.isfinite(rn)
        stationary = finite & (rank > 0) & (dof > 0) & (grad <= tolerance * jn * rn)
        ratio = rn * rn / np.maximum(dof, 1)
    # The noise level comes from the rows that fit (a batch that mostly fits is clean) and
    # the full-rank stationary ones; a rank-deficient row is judged against them.
    ref = (np.asarray(fit, dtype=bool) & finite) | (stationary & (rank == nu))
    if not ref.any():
        ref = stationary
    if not ref.any():
        return out
    level = float(np.median(ratio[ref]))
    return stationary & (ratio <= NOISE_OUTLIER_RATIO * level)


# Largest number of matrix entries one batched SVD of ``tight_constraint_rank`` holds.
_RANK_CHUNK_ENTRIES = 4_000_000


def tight_constraint_rank(B: Any, tight: np.ndarray) -> np.ndarray:
    """Rank of ``B`` restricted to each transition's tight rows.

    ``B`` is the ``(m, nu)`` matrix through which the goal enters the constraints'
    right-hand side (dense or scipy sparse), ``tight`` an ``(N, m)`` bool array of the
    constraints tight at each observed action (equalities always are). Transitions
    sharing a tight pattern share one SVD; rows of ``B`` that are zero are dropped first.
    Returns ``(N,)`` ints, with the same tolerance as ``jacobian_rank``.
    """
    Bd = B.toarray() if hasattr(B, "toarray") else np.asarray(B, dtype=float)
    tight = np.asarray(tight, dtype=bool)
    n, nu = tight.shape[0], Bd.shape[1]
    if n == 0:
        return np.zeros(0, dtype=int)
    controlled = np.flatnonzero(np.any(Bd != 0, axis=1))
    if controlled.size == 0 or nu == 0:
        return np.zeros(n, dtype=int)
    Bc = Bd[controlled]
    patterns, inverse = np.unique(tight[:, controlled], axis=0, return_inverse=True)
    ranks = np.empty(patterns.shape[0], dtype=int)
    per = max(1, _RANK_CHUNK_ENTRIES // max(1, Bc.size))
    for start in range(0, patterns.shape[0], per):
        mask = patterns[start:start + per]
        ranks[start:start + per] = jacobian_rank(mask[:, :, None] * Bc[None])
    return ranks[np.asarray(inverse).reshape(-1)]


@dataclass(frozen=True)
class Batch:
    """Validated inputs of one solve, column-major for CasADi.

    ``z`` is ``(n_input, N)``, ``y`` is ``(n_target, N)``, ``p`` one ``(rows, N*cols)``
    block per parameter symbol, ``init`` is ``(N, nu)`` or None.
    """

    z: np.ndarray
    y: np.ndarray
    p: list[np.ndarray]
    init: np.ndarray | None
    prior: np.ndarray | None = None
    """``(N, nu)`` prior goals ``g0``, or None (no prior)."""
    prior_weight: np.ndarray | None = None
    """``(nu, nu)`` prior weight ``W`` of ``|W (g - g0)|^2`` (set whenever ``prior`` is)."""
    noise_variance: float | None = None
    """A known ``sigma^2`` for the goals' covariance, or None (estimated)."""
    return_covariance: bool = False
    """Whether the result carries the full ``(N, nu, nu)`` goal covariance."""

    @property
    def n(self) -> int:
        return int(self.z.shape[1])

    def take(self, idx: np.ndarray) -> Batch:
        """The sub-batch of the transitions ``idx``."""
        return Batch(
            z=self.z[:, idx],
            y=self.y[:, idx],
            p=[_take_param(b, idx, self.n) for b in self.p],
            init=None if self.init is None else self.init[idx],
            prior=None if self.prior is None else self.prior[idx],
            prior_weight=self.prior_weight,
            noise_variance=self.noise_variance,
            return_covariance=self.return_covariance,
        )

    def prior_residual(self, u: np.ndarray, rows: np.ndarray | None = None
                       ) -> np.ndarray | None:
        """``W (u - g0)`` ``(k, nu)`` for the goals ``u`` of ``rows`` (None without a prior)."""
        if self.prior is None or self.prior_weight is None:
            return None
        g0 = self.prior if rows is None else self.prior[rows]
        return (u - g0) @ self.prior_weight.T


def _take_param(block: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
    r = block.shape[0]
    c = block.shape[1] // max(n, 1)
    return block.reshape(r, n, c)[:, idx, :].reshape(r, -1)


# Why a method for one kind of controller does not apply to the other kind.
_KIND_REASONS = {
    "explicit": ("it inverts explicit policies (ExplicitPolicy); an ImplicitPolicy is "
                 "inverted with 'dual_lp' (LPs) or 'kkt' (QPs and NLPs)"),
    "implicit": ("it inverts optimisation-based controllers (ImplicitPolicy); this "
                 "controller is explicit, use 'auto', 'analytic' or 'gauss_newton'"),
}


class InverseMethod(ABC):
    """One way of inverting a forward map, registered in ``ohio_opt.inverse.derive``.

    ``controllers`` says which declarations it inverts: ``"explicit"`` (a ``ForwardMap``
    composed from ``ExplicitPolicy``) or ``"implicit"`` (an ``ImplicitMap`` of
    ``ImplicitPolicy``); ``auto`` whether ``method="auto"`` may choose it (the first
    registered one that applies is chosen). Subclasses refine ``check``.
    """

    name: ClassVar[str]
    Settings: ClassVar[type]
    controllers: ClassVar[str] = "explicit"
    auto: ClassVar[bool] = False

    def __init__(self, fmap: Any, settings: Any) -> None:
        self.fmap = fmap
        self.settings = settings

    @classmethod
    def applies_to(cls, fmap: Any) -> str | None:
        """None if the method applies to ``fmap``, else the reason it does not."""
        kind = "implicit" if getattr(fmap, "implicit", False) else "explicit"
        if kind != cls.controllers:
            return _KIND_REASONS[cls.controllers]
        return cls.check(fmap)

    @classmethod
    def check(cls, fmap: Any) -> str | None:
        """Method-specific conditions on a map of the right kind (None: it applies)."""
        return None

    @abstractmethod
    def solve(self, batch: Batch) -> InverseResult:
        """Recover goals for a validated batch."""

    def forward(self, z: np.ndarray, u: np.ndarray, p: list[np.ndarray]) -> np.ndarray:
        """What the controller produces under goals ``u`` ``(N, nu)``: ``(N, n_target)``.

        ``z`` is ``(n_input, N)`` and ``p`` the param blocks, as in a ``Batch``.
        """
        (y,) = self.fmap.value(z, u.T, *p)
        return np.asarray(y).T

    def result(
        self,
        goals: np.ndarray,
        residual: np.ndarray,
        converged: np.ndarray,
        *,
        iterations: np.ndarray | None = None,
        fallback_used: np.ndarray | None = None,
        rank: np.ndarray | None = None,
        uncertainty: tuple[np.ndarray | None, ...] | None = None,
    ) -> InverseResult:
        """This method's ``InverseResult``: no iterations and no fallback unless given.

        ``uncertainty`` is ``goal_uncertainty``'s ``(std, covariance, noise_variance,
        dof)``, or None where the method has none.
        """
        n = int(np.shape(goals)[0])
        std, cov, var, dof = uncertainty if uncertainty is not None else (None,) * 4
        return InverseResult(
            goals=goals,
            residual=residual,
            converged=converged,
            iterations=np.zeros(n, dtype=int) if iterations is None else iterations,
            method=self.name,
            fallback_used=np.zeros(n, dtype=bool) if fallback_used is None else fallback_used,
            rank=rank,
            goal_std=std,
            goal_covariance=cov,
            noise_variance=var,
            residual_dof=dof,
        )

    @classmethod
    def make_settings(cls, options: dict[str, Any]) -> Any:
        """The method's settings from keyword options, refusing unknown names early."""
        check_option_names(options, cls.Settings, f"method {cls.name!r}")
        settings = cls.Settings(**options)  # a MethodSettings validates its values
        if not isinstance(settings, MethodSettings):
            validate = getattr(settings, "validate", None)
            if validate is not None:
                validate()
        return settings


class MethodSettings:
    """Base of every inverse method's settings class (each a frozen dataclass).

    Construction refuses what the dataclass would report as a bare ``TypeError``:
    unknown field names (an ``InputError`` listing the valid ones, with the closest
    match), more positional values than fields, and a field given twice. Then the
    values are checked by ``validate`` (subclasses override it), so a settings object
    built by hand is refused as early as one built by ``derive_inverse(..., option=)``.
    """

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
        if len(args) > len(names):
            raise InputError(
                f"{cls.__name__} takes at most {len(names)} settings, got {len(args)} "
                f"positional values; pass them by name ({', '.join(names)})."
            )
        twice = [k for k in names[: len(args)] if k in kwargs]
        if twice:
            raise InputError(
                f"{cls.__name__} got {', '.join(map(repr, twice))} both by position and "
                f"by name; give each setting once."
            )
        check_option_names(kwargs, cls, cls.__name__)
        return super().__new__(cls)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Refuse bad values with an ``InputError`` (nothing to check here)."""


def check_option_names(options: Any, settings_class: type, owner: str) -> None:
    """Refuse option names that are not fields of ``settings_class``, suggesting the closest.

    Raises ``InputError`` listing the valid names (and a close match found with difflib).
    """
    fields = [f.name for f in dataclasses.fields(settings_class)]
    unknown = [k for k in options if k not in fields]
    if not unknown:
        return
    hints = []
    for k in unknown:
        close = difflib.get_close_matches(str(k), fields, n=1, cutoff=0.6)
        if close:
            hints.append(f"{k!r} (did you mean {close[0]!r}?)")
        else:
            hints.append(repr(k))
    raise InputError(
        f"{owner} got unknown option(s) {', '.join(hints)}; the valid options are "
        f"{', '.join(sorted(fields))}."
    )


def _is_real_scalar(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(
        v, bool | np.bool_
    )


def check_real(value: Any, name: str, *, minimum: float | None = None,
               strict: bool = True) -> float:
    """A finite real scalar setting (numpy scalars accepted, bools refused).

    With ``minimum``, the value must be above it (``strict``) or at least it.
    """
    ok = _is_real_scalar(value) and bool(np.isfinite(value))
    if ok and minimum is not None:
        ok = value > minimum if strict else value >= minimum
    if not ok:
        bound = "" if minimum is None else (
            f" {'>' if strict else '>='} {minimum:g}")
        raise InputError(
            f"{name} must be a finite real number{bound}, got {value!r}"
            + (f" of type {type(value).__name__}" if not _is_real_scalar(value) else "")
            + "."
        )
    return float(value)


def check_positive_int(value: Any, name: str, minimum: int = 1) -> int:
    """An integer setting of at least ``minimum`` (numpy integers accepted, bools refused)."""
    if not (isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
            and value >= minimum):
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}.")
    return int(value)


def lp_tight_rank(
    A_ub: Any,
    B_ub: Any,
    B_eq: Any,
    X: np.ndarray,
    b0_ub: np.ndarray,
    goals: np.ndarray,
    tol: float,
) -> np.ndarray:
    """``InverseResult.rank`` of an inverse LP: the goal's effect on the tight constraints.

    The forward LP is ``A_ub x <= b0_ub + B_ub u`` and ``A_eq x = b0_eq + B_eq u`` (``B_eq``
    None or with no rows when there are no equalities; matrices dense or scipy sparse).
    At an observed ``x`` (rows of ``X``) and recovered ``u`` (rows of ``goals``),
    inequality rows with slack at most ``tol * (1 + |A_ub x|)`` are tight, equalities
    always are. The observed ``x`` stays optimal for every goal that keeps those rows
    tight (and the others slack), so the directions in the null space of ``B`` restricted
    to them are not determined by the data. Rows with non-finite goals get -1 ("not
    computed").
    """
    n = X.shape[0]
    ax_ub = np.asarray(A_ub @ X.T).T.reshape(n, -1)
    slack = b0_ub + np.asarray(B_ub @ np.nan_to_num(goals).T).T.reshape(n, -1) - ax_ub
    tight = slack <= tol * (1.0 + np.abs(ax_ub))
    B = B_ub
    if B_eq is not None and B_eq.shape[0]:
        import scipy.sparse as sp

        B = sp.vstack([sp.csr_matrix(B_ub), sp.csr_matrix(B_eq)], format="csr")
        tight = np.hstack([tight, np.ones((n, B_eq.shape[0]), dtype=bool)])
    rank = tight_constraint_rank(B, tight)
    return np.where(np.isfinite(goals).all(axis=1), rank, -1)


def lp_auxiliary_rank(B: Any, A_aux: Any, tight: np.ndarray, movable: np.ndarray) -> np.ndarray:
    """``InverseResult.rank`` of an inverse LP whose auxiliaries ``z`` are not observed.

    The constraints are ``A_obs a + A_aux z <= b0 + B u`` (with equalities among the rows),
    ``tight`` ``(N, m)`` marks the rows tight at each solution (equalities always are)
    and ``movable`` ``(N, n_aux)`` the auxiliaries that may move both ways there (free
    ones, and nonnegative ones away from their bound). A goal step ``du`` is invisible in
    the data when an auxiliary step ``dz`` absorbs it on the tight rows, ``A_aux,T dz =
    B_T du``, so the identifiable rank is ``rank([B_T, A_aux,T]) - rank(A_aux,T)`` over the
    tight rows and movable columns. Transitions sharing a pattern share one pair of SVDs.
    Returns ``(N,)`` ints (the tolerance of ``jacobian_rank``).
    """
    Bd = B.toarray() if hasattr(B, "toarray") else np.asarray(B, dtype=float)
    Ad = A_aux.toarray() if hasattr(A_aux, "toarray") else np.asarray(A_aux, dtype=float)
    tight = np.asarray(tight, dtype=bool)
    movable = np.asarray(movable, dtype=bool)
    n, nu = tight.shape[0], Bd.shape[1]
    if n == 0:
        return np.zeros(0, dtype=int)
    # Rows tight nowhere and auxiliaries movable nowhere play no part: drop them first.
    rows = np.flatnonzero((np.any(Bd != 0, axis=1) | np.any(Ad != 0, axis=1))
                          & tight.any(axis=0))
    cols = np.flatnonzero(movable.any(axis=0))
    if rows.size == 0 or nu == 0:
        return np.zeros(n, dtype=int)
    M = np.hstack([Bd[rows], Ad[np.ix_(rows, cols)]])
    nz = cols.size
    keys = np.hstack([tight[:, rows], movable[:, cols]])
    patterns, inverse = np.unique(keys, axis=0, return_inverse=True)
    ranks = np.empty(patterns.shape[0], dtype=int)
    per = max(1, _RANK_CHUNK_ENTRIES // max(1, M.size))
    for start in range(0, patterns.shape[0], per):
        pat = patterns[start:start + per]
        row_mask = pat[:, : rows.size, None]
        col_mask = np.hstack([np.ones((pat.shape[0], nu), dtype=bool), pat[:, rows.size:]])
        masked = row_mask * M[None] * col_mask[:, None, :]
        full = jacobian_rank(masked)
        aux = jacobian_rank(masked[:, :, nu:]) if nz else np.zeros(pat.shape[0], dtype=int)
        ranks[start:start + per] = full - aux
    return ranks[np.asarray(inverse).reshape(-1)]


def whitener(covariance: Any, n: int) -> np.ndarray | None:
    """``L^T`` with ``L L^T = covariance^{-1}``, so ``|L^T r|^2`` is the weighted cost."""
    if covariance is None:
        return None
    cov = as_real_array(covariance, "covariance", expected="matrix")
    if cov.ndim == 1:
        cov = np.diag(cov)
    if cov.shape != (n, n) or not np.all(np.isfinite(cov)):
        raise InputError(
            f"covariance must be a finite ({n}, {n}) matrix or a length-{n} diagonal, "
            f"got shape {cov.shape}."
        )
    if not np.allclose(cov, cov.T, atol=1e-12 * max(1.0, float(np.abs(cov).max()))):
        raise InputError("covariance must be symmetric.")
    try:
        L = np.linalg.cholesky(np.linalg.inv(cov))
    except np.linalg.LinAlgError as err:
        raise InputError("covariance must be positive definite.") from err
    return np.ascontiguousarray(L.T)


def goal_box(lower: Any, upper: Any, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """Validated goal bounds, broadcast to ``(nu,)``."""
    lo = np.full(nu, -np.inf) if lower is None else _bound(lower, "lower", nu)
    hi = np.full(nu, np.inf) if upper is None else _bound(upper, "upper", nu)
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        raise InputError(
            f"goal bounds need lower <= upper and no NaN, got lower={lo}, upper={hi}."
        )
    return lo, hi


def _bound(value: Any, name: str, nu: int) -> np.ndarray:
    arr = as_real_array(value, f"goal bound {name}", expected=f"scalar or length-{nu} vector")
    try:
        return np.broadcast_to(arr, (nu,)).copy()
    except ValueError as err:
        raise InputError(
            f"goal bound {name} must be a scalar or have the goal's width {nu}, got shape "
            f"{arr.shape}."
        ) from err


def initial_goals(init: Any, batch: Batch, fmap: Any, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The starting goals: the user's, the target where it has the goal's width, or zeros."""
    n, nu = batch.n, fmap.n_goal
    if batch.init is not None:
        u0 = batch.init.copy()
    elif init == "target" or (init == "auto" and fmap.case == "state" and fmap.n_target == nu):
        if fmap.n_target != nu:
            raise InputError(
                f"init='target' needs targets of the goal's width {nu}, but targets have "
                f"width {fmap.n_target}; use init='zeros' or pass init=array."
            )
        u0 = batch.y.T.copy()
    else:
        u0 = np.zeros((n, nu))
    # Start inside the box, or the projected methods begin infeasible.
    finite_lo = np.where(np.isfinite(lo), lo, -np.inf)
    finite_hi = np.where(np.isfinite(hi), hi, np.inf)
    return np.clip(u0, finite_lo, finite_hi)


def tolerance_of(batch: Batch, tolerance: float) -> np.ndarray:
    """Per-transition residual tolerance ``tolerance * (1 + |y|)``."""
    return tolerance * (1.0 + np.linalg.norm(batch.y, axis=0))


def prior_terms(prior: Any, prior_weight: Any, n: int, nu: int
                ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Validated ``(g0 (n, nu), W (nu, nu))`` of a goal prior ``|W (g - g0)|^2``.

    ``prior`` is ``(n, nu)`` or ``(nu,)`` (one prior goal for every transition);
    ``prior_weight`` a scalar (``w I``), a ``(nu,)`` diagonal or a ``(nu, nu)`` matrix,
    default 1. Both None: no prior. Refuses a weight without a prior, wrong shapes,
    non-finite values and negative scalar or diagonal weights (``InputError``).
    """
    if prior is None:
        if prior_weight is not None:
            raise InputError(
                "prior_weight was given without prior; pass prior=(N, n_goal) or (n_goal,) "
                "prior goals as well, or drop prior_weight."
            )
        return None, None
    g0 = as_real_array(prior, "prior", expected=f"array of shape (N, {nu}) or ({nu},)")
    if g0.ndim == 1 and g0.shape == (nu,):
        g0 = np.broadcast_to(g0, (n, nu))
    if g0.shape != (n, nu):
        raise InputError(
            f"prior must have shape ({n}, {nu}) (one prior goal per transition) or ({nu},) "
            f"(the same for all), got {g0.shape}."
        )
    if not np.all(np.isfinite(g0)):
        row = int(np.argwhere(~np.isfinite(g0))[0][0])
        raise InputError(
            f"prior contains non-finite values (first in row {row}); give a finite prior "
            f"goal for every transition."
        )
    w = 1.0 if prior_weight is None else prior_weight
    W = as_real_array(w, "prior_weight", expected=f"scalar, ({nu},) or ({nu}, {nu}) array")
    if not np.all(np.isfinite(W)):
        raise InputError("prior_weight must be finite.")
    if W.ndim == 0 or W.shape == (nu,):
        if np.any(W < 0):
            raise InputError(
                f"prior_weight must be >= 0 (a scalar or a diagonal), got {w!r}; the "
                f"penalty is |W (g - g0)|^2."
            )
        W = np.diag(np.broadcast_to(W, (nu,)).astype(float))
    elif W.shape != (nu, nu):
        raise InputError(
            f"prior_weight must be a scalar, a length-{nu} diagonal or a ({nu}, {nu}) matrix, "
            f"got shape {W.shape}."
        )
    return np.ascontiguousarray(g0, dtype=float), np.ascontiguousarray(W, dtype=float)


def prior_converged(
    batch: Batch,
    goals: np.ndarray,
    J: np.ndarray,
    r_w: np.ndarray,
    residual: np.ndarray,
    tol: np.ndarray,
    rank: np.ndarray,
    extra: np.ndarray | None = None,
) -> np.ndarray:
    """``InverseResult.converged``, with the regularised-problem rule under a prior.

    ``J`` ``(N or 1, ny, nu)`` and ``r_w`` ``(N, ny)`` are the whitened Jacobian and
    residual at ``goals``, ``residual`` the data residual and ``tol`` its per-transition
    tolerance; ``extra`` an added ``(nu, nu)`` precision (a ridge, toward zero).
    """
    ok = np.isfinite(goals).all(axis=1) & (residual <= tol)
    pr = batch.prior_residual(goals)
    if pr is None or batch.prior_weight is None:
        return ok
    W = batch.prior_weight
    grad = np.einsum("nji,nj->ni", np.broadcast_to(J, (goals.shape[0], *J.shape[1:])), r_w)
    grad = grad + pr @ W
    jn = np.linalg.norm(J.reshape(J.shape[0], -1), axis=1)
    scale = jn + np.linalg.norm(W)
    if extra is not None:
        grad = grad + goals @ extra.T
        scale = scale + np.linalg.norm(extra)
    stationary = np.linalg.norm(grad, axis=1) <= tol * scale
    stationary &= np.isfinite(grad).all(axis=1)
    return ok | (stationary & (np.asarray(rank) > 0) & np.isfinite(goals).all(axis=1))


def goal_uncertainty(
    batch: Batch,
    J: np.ndarray,
    residual: np.ndarray,
    whitened: bool,
    extra: np.ndarray | None = None,
    pool: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
    """Laplace covariance of the recovered goals: ``sigma^2 (J^T J + W^T W + extra)^{-1}``.

    ``J`` is the whitened ``(N, ny, nu)`` Jacobian at the goals (or ``(1, ny, nu)``
    shared by all), ``residual`` the ``(N,)`` data residual, ``whitened`` whether the
    method weights the fit by a given target covariance (then ``sigma^2 = 1``), ``extra``
    an added precision, ``(nu, nu)`` or one per transition ``(N, nu, nu)`` (a ridge, a
    temporal prior), ``pool`` the ``(N,)`` rows whose residuals enter the pooled noise
    estimate (default every finite one; the numerical methods pass the converged ones).
    Returns ``(std (N, nu), covariance or None,
    noise_variance (N,), residual_dof (N,))`` as documented on ``InverseResult``.
    """
    n = int(residual.shape[0])
    J = np.asarray(J, dtype=float)
    nu = J.shape[2]
    ny = J.shape[1]
    if extra is not None and extra.ndim == 3 and J.shape[0] != extra.shape[0]:
        J = np.broadcast_to(J, (extra.shape[0], ny, nu))
    rows = [np.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)]
    if batch.prior_weight is not None:
        rows.append(np.broadcast_to(batch.prior_weight, (J.shape[0], nu, nu)))
    if extra is not None:
        # A precision P = R^T R enters as the rows R (its symmetric square root).
        vals, vecs = np.linalg.eigh(extra)
        root = (vecs * np.sqrt(np.maximum(vals, 0.0))[..., None, :]) @ np.swapaxes(
            vecs, -1, -2)
        rows.append(np.broadcast_to(root, (J.shape[0], nu, nu)))
    stacked = np.concatenate(rows, axis=1) if len(rows) > 1 else rows[0]
    if J.shape[0] == 0 or nu == 0:
        empty = np.zeros((n, nu))
        return (empty, np.zeros((n, nu, nu)) if batch.return_covariance else None,
                np.full(n, np.nan), np.zeros(n))
    _, sv, vt = np.linalg.svd(stacked, full_matrices=False)
    top = sv[:, :1]
    good = sv > RANK_RTOL * np.maximum(top, 1e-300)
    inv_sq = np.where(good, 1.0 / np.where(good, sv, 1.0) ** 2, 0.0)  # (K, nu)
    V = np.swapaxes(vt, 1, 2)  # columns are the right singular vectors
    # Components with weight on an undetermined direction have infinite variance.
    free = np.einsum("kjm,km->kj", V * V, (~good).astype(float)) > 1e-12
    C = np.einsum("kjm,km,klm->kjl", V, inv_sq, V)
    JtJ = np.swapaxes(rows[0], 1, 2) @ rows[0]
    dof = ny - np.einsum("kjl,kjl->k", C, JtJ)
    dof = np.maximum(dof, 0.0)
    shared = J.shape[0] == 1 and n != 1  # one map for the whole batch: broadcast views
    if shared:
        dof = np.broadcast_to(dof, (n,))
    if batch.noise_variance is not None:
        sigma2 = float(batch.noise_variance)
    elif whitened:
        sigma2 = 1.0
    else:
        fin = np.isfinite(residual)
        if pool is not None and np.any(fin & pool):
            fin = fin & np.asarray(pool, dtype=bool)
        denom = float(np.sum(dof[fin]))
        sigma2 = (float(np.sum(residual[fin] ** 2)) / denom
                  if denom > 1e-9 * max(1, n) else float("nan"))
    var = sigma2 * np.einsum("nii->ni", C)
    std = np.where(free, np.inf, np.sqrt(np.maximum(var, 0.0)))
    cov = None
    if batch.return_covariance:
        cov = sigma2 * np.array(C, dtype=float)
        cov = np.where(free[:, :, None] | free[:, None, :], 0.0, cov)
        idx = np.arange(nu)
        cov[:, idx, idx] = np.where(free, np.inf, cov[:, idx, idx])
    if shared:
        std = np.broadcast_to(std, (n, nu))
        cov = None if cov is None else np.broadcast_to(cov, (n, nu, nu))
    return std, cov, np.broadcast_to(np.float64(sigma2), (n,)), dof
