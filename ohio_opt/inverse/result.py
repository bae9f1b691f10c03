"""``InverseResult``: the recovered goals of a batch and the full status of each.

Every inverse method returns one (``InverseMethod.result`` builds it); ``rank``,
``goal_range`` and the uncertainty fields are filled by ``identifiability`` and
``priors``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["InverseResult"]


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
