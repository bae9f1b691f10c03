"""``Inverse`` and ``derive_inverse``: from a declared controller to a batched inverse.

The declarations are composed into a forward map (``problem.py``: a ``ForwardMap`` for
explicit policies, an ``ImplicitMap`` for implicit ones), and the method is chosen from
``registry()``, where each method says through ``applies_to`` whether it inverts the map
and, if not, why:

============================  =====================================================
declared controller            ``method="auto"`` gives
============================  =====================================================
explicit, affine in the goal   ``"analytic"`` (Moore-Penrose; ``"regularised_analytic"``
                               selectable)
explicit, nonlinear            ``"gauss_newton"`` (``"adam"``, ``"cem"`` selectable)
implicit LP                    ``"dual_lp"`` (inverse LP; with auxiliary decision
                               variables, the alternating auxiliary-variable one)
implicit QP / NLP              ``"kkt"`` (Gauss-Newton on KKT sensitivities)
============================  =====================================================
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from .._batch import as_batch
from .._validation import as_real_array, positive_int, real
from .._validation import horizon as check_horizon
from ..declarations import Dynamics, ExplicitPolicy, ImplicitPolicy, check_finite_constants
from ..errors import (
    ConvergenceWarning,
    IdentifiabilityWarning,
    InputError,
    InverseError,
    MethodNotApplicableError,
)
from .analytic import Analytic, RegularisedAnalytic
from .contract import Batch, InverseMethod
from .numerical import CEM, Adam, GaussNewton
from .priors import prior_terms
from .problem import ForwardMap, ImplicitMap, compose, compose_implicit
from .result import InverseResult

__all__ = ["derive_inverse", "choose_method", "Inverse", "InverseResult", "METHODS",
           "registry", "warn_if_unidentifiable"]

@functools.cache
def registry() -> tuple[type[InverseMethod], ...]:
    """Every inverse method: the one table ``derive_inverse`` chooses from.

    In the order ``method="auto"`` tries them (among those with ``auto`` set and for the
    controller's kind, the first whose ``applies_to`` accepts the map is chosen). Several
    classes may share a name (``dual_lp``, with and without auxiliary decision
    variables); a forced ``method=`` uses the first of them that applies. The methods of
    implicit controllers are imported on the first call (they need scipy.sparse and the
    solvers), which keeps ``import ohio_opt`` light.
    """
    from .auxiliary_lp import AuxiliaryDualLP
    from .implicit import KKT, DualLP

    return (Analytic, RegularisedAnalytic, GaussNewton, Adam, CEM, DualLP, AuxiliaryDualLP,
            KKT)


# The names of ``registry()``, without importing it (a test checks that they agree).
METHODS: tuple[str, ...] = (
    "auto", "analytic", "regularised_analytic", "gauss_newton", "adam", "cem", "dual_lp", "kkt",
)


class Inverse:
    """A derived inverse: call ``solve`` on batches of transitions.

    Attributes
    ----------
    method : str
        The inverse method in use.
    case : {"state", "action"}
        ``"state"``: goals from start and end states (with dynamics); ``"action"``: goals
        from observed states and actions.
    horizon : int
        Low-level steps per high-level step.
    settings : dataclass
        The method's settings, defaults filled in.
    """

    def __init__(self, fmap: ForwardMap | ImplicitMap, impl: InverseMethod) -> None:
        self._fmap = fmap
        self._impl = impl

    @property
    def method(self) -> str:
        return self._impl.name

    @property
    def case(self) -> str:
        return self._fmap.case

    @property
    def horizon(self) -> int:
        return self._fmap.horizon

    @property
    def n_state(self) -> int:
        return self._fmap.n_state

    @property
    def n_goal(self) -> int:
        return self._fmap.n_goal

    @property
    def n_action(self) -> int:
        return self._fmap.n_action

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of the per-transition params, in the column order ``solve`` takes."""
        return self._fmap.layout.names

    @property
    def settings(self) -> Any:
        return self._impl.settings

    def describe(self) -> dict[str, Any]:
        """A JSON-serialisable summary, recorded in relabelled datasets' metadata."""
        settings = {
            k: (v if isinstance(v, int | float | str | bool | type(None)) else repr(v))
            for k, v in dataclasses.asdict(self._impl.settings).items()
        }
        return {
            "method": self.method,
            "case": self.case,
            "horizon": self.horizon,
            "n_state": self.n_state,
            "n_goal": self.n_goal,
            "n_action": self.n_action,
            "params": list(self.param_names),
            "settings": settings,
        }

    def __repr__(self) -> str:
        return (
            f"Inverse(method={self.method!r}, case={self.case!r}, horizon={self.horizon}, "
            f"n_goal={self.n_goal})"
        )

    def forward(self, states: Any, goals: Any, *, params: Any = None) -> np.ndarray:
        """What the controller produces under ``goals``: ``s_T`` or the stacked actions.

        Takes ``states`` as ``solve`` does and returns ``(N, n_target)``.
        """
        z = self._states(states)
        n = z.shape[1]
        u = as_batch(goals, "goals", self.n_goal, n)
        p = self._fmap.layout.to_columns(params, n)
        return np.asarray(self._impl.forward(z, u, p))

    def _states(self, states: Any) -> np.ndarray:
        fm = self._fmap
        arr = as_real_array(states, "states", expected=f"array of shape (N, {fm.n_state})")
        if fm.case == "action" and fm.horizon > 1 and arr.ndim == 3:
            if arr.shape[1:] != (fm.horizon, fm.n_state):
                raise InputError(
                    f"states must have shape (N, {fm.horizon}, {fm.n_state}) (the observed "
                    f"states of each window), got {arr.shape}."
                )
            arr = arr.reshape(arr.shape[0], -1)
        if fm.case == "action" and fm.horizon > 1 and arr.ndim == 2 and arr.shape[1] == fm.n_state:
            raise InputError(
                f"with horizon={fm.horizon} and no dynamics, goals are recovered from the "
                f"observed states of every step: pass states of shape (N, {fm.horizon}, "
                f"{fm.n_state}), or pass dynamics to derive_inverse for the state-only case."
            )
        return as_batch(arr, "states", fm.n_input).T

    def solve(
        self,
        states: Any,
        targets: Any = None,
        *,
        actions: Any = None,
        params: Any = None,
        init: Any = None,
        prior: Any = None,
        prior_weight: Any = None,
        noise_variance: float | None = None,
        return_covariance: bool = False,
    ) -> InverseResult:
        """Recover the goal of every transition in a batch.

        With a ``prior`` every method minimises ``|f(s, g) - target|^2_{Sigma^-1} + |W (g -
        g0)|^2`` instead of the data term alone: the analytic method in closed form (a
        batched stacked least squares), Gauss-Newton and ``kkt`` with the prior as extra
        residual rows ``W (g - g0)`` (restarts and the CEM fallback too), Adam,
        ``regularised_analytic`` and CEM with the prior term in their objective, and
        ``dual_lp`` with an L1 prior: among the goals that keep the observed action
        optimal, one with the least ``|W (g - g0)|_1``. ``InverseResult.residual`` stays the
        data mismatch alone; see ``InverseResult.converged`` for its meaning under a prior.

        Parameters
        ----------
        states : (N, ns) array, or (N, horizon, ns) in the observed-action case
            The state where each high-level step begins (with dynamics), or the observed
            state at every low-level step of the window (without).
        targets : (N, ns) array
            The observed state after ``horizon`` low-level steps (state-only case).
        actions : (N, na) or (N, horizon, na) array
            The observed low-level actions (observed-action case).
        params : (N, n_params) array or dict of arrays by name, optional
            Values of the declared params per transition; see ``param_names``.
        init : (N, nu) array or callable, optional
            Starting goals for the iterative methods: an array, or a function called
            with the state where each window begins, ``(N, n_state)``, that returns them
            (for instance ``lambda s: s[:, :2]`` to start a position goal at the robot).
            Gauss-Newton and ``kkt`` start there first and try their multi-start where
            that fails (``multistart=``); without it they start at the ``init`` setting.
        prior : (N, nu) or (nu,) array, optional
            Prior goals ``g0`` (one per transition, or one for all).
        prior_weight : scalar, (nu,) or (nu, nu) array, optional
            ``W`` of the penalty ``|W (g - g0)|^2``: ``w I``, a diagonal, or a matrix;
            default 1 when a prior is given. As ``W -> 0`` the goals tend to the best fit
            nearest ``g0``: the goals without a prior where the data determine them, the
            prior's values in the directions they do not (for any ``W > 0``, with an
            isotropic ``W`` and the closed form or Gauss-Newton).
        noise_variance : float, optional
            A known ``sigma^2`` of the target noise for ``goal_std``; by default it is
            estimated from the residuals (see ``InverseResult.noise_variance``).
        return_covariance : bool
            Also return the full ``(N, nu, nu)`` goal covariance (``goal_covariance``).

        Returns
        -------
        InverseResult
        """
        batch = self._batch(states, targets, actions, params, init, prior, prior_weight,
                            noise_variance, return_covariance)
        result = self._impl.solve(batch)
        if batch.prior is None:  # under a prior the free directions take the prior's values
            warn_if_unidentifiable(result, self.n_goal)
        return result

    def solve_trajectory(
        self,
        states: Any,
        targets: Any = None,
        *,
        episodes: Any,
        temporal_prior: float,
        actions: Any = None,
        params: Any = None,
        init: Any = None,
        prior: Any = None,
        prior_weight: Any = None,
        noise_variance: float | None = None,
        return_covariance: bool = False,
        max_iterations: int = 50,
    ) -> InverseResult:
        """Recover the goals of consecutive windows jointly, with a smoothness prior.

        Minimises ``sum_k |f(s_k, g_k) - target_k|^2_{Sigma^-1} + |W (g_k - g0_k)|^2 +
        temporal_prior * sum |g_k - g_{k-1}|^2`` over all goals of the batch, the last sum
        over consecutive rows of the same episode (rows must be in episode order). Maps
        affine in the goal are solved exactly by one banded Cholesky factorisation of the
        block-tridiagonal normal equations for all episodes at once; nonlinear maps (any
        explicit method, and ``kkt``) by Levenberg-Marquardt on the same structure,
        started from ``init`` or else from this method's per-window goals. ``dual_lp`` is
        refused. ``goal_std`` is the Laplace standard deviation of each goal's marginal
        in the joint problem.

        Parameters
        ----------
        episodes : (N,) array
            An episode label per row; row ``k`` is linked to row ``k - 1`` when they have
            the same label.
        temporal_prior : float
            ``lambda >= 0``; 0 gives the per-window goals (with the same priors).
        max_iterations : int
            Levenberg-Marquardt iterations at most (nonlinear maps).

        The other parameters are those of ``solve``.
        """
        from .trajectory import solve_joint

        lam = real(temporal_prior, "temporal_prior", minimum=0.0, strict=False)
        iters = positive_int(max_iterations, "max_iterations")
        batch = self._batch(states, targets, actions, params, init, prior, prior_weight,
                            noise_variance, return_covariance)
        labels = np.asarray(episodes)
        if labels.shape != (batch.n,):
            raise InputError(
                f"episodes must hold one label per row, shape ({batch.n},), got "
                f"{labels.shape}."
            )
        link = np.zeros(batch.n, dtype=bool)
        link[1:] = labels[1:] == labels[:-1]
        start = None
        if not getattr(self._fmap, "is_affine", False) or self._has_bounds():
            start = batch.init
            if start is None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", IdentifiabilityWarning)
                    start = self._impl.solve(batch).goals
        result = solve_joint(self._impl, batch, link, lam, start, iters)
        if batch.prior is None and lam == 0:
            warn_if_unidentifiable(result, self.n_goal)
        return result

    def _init(self, init: Any, z: np.ndarray, n: int) -> np.ndarray:
        """The validated ``(N, n_goal)`` starting goals: ``init`` itself, or ``init(states)``
        of the state where each window begins."""
        fm = self._fmap
        if callable(init):
            start = np.array(z[: fm.n_state].T)
            got = init(start)
            try:
                return as_batch(got, "init(states)", fm.n_goal, n)
            except InputError as err:
                raise InputError(
                    f"init was called with the start states, shape ({n}, {fm.n_state}), and "
                    f"must return the starting goals, shape ({n}, {fm.n_goal}): {err}"
                ) from err
        if isinstance(init, str):
            raise InputError(
                f"init= of solve takes an array of shape ({n}, {fm.n_goal}) or a function "
                f"of the start states returning one, got {init!r}; the named starts "
                f"('auto', 'zeros', 'target') are a setting: derive_inverse(..., init=)."
            )
        return as_batch(init, "init", fm.n_goal, n)

    def _has_bounds(self) -> bool:
        s = self._impl.settings
        return getattr(s, "lower", None) is not None or getattr(s, "upper", None) is not None

    def _batch(self, states: Any, targets: Any, actions: Any, params: Any, init: Any,
               prior: Any, prior_weight: Any, noise_variance: Any,
               return_covariance: Any) -> Batch:
        """The validated ``Batch`` of a solve (see ``solve`` for the arguments)."""
        fm = self._fmap
        z = self._states(states)
        n = z.shape[1]
        if fm.case == "state":
            if actions is not None:
                raise InputError(
                    "this inverse was derived with dynamics (the state-only case); pass the "
                    "observed next states as targets, not actions."
                )
            if targets is None:
                raise InputError(
                    "targets are missing: pass the observed states after the horizon, shape "
                    f"(N, {fm.n_state})."
                )
            y = as_batch(targets, "targets", fm.n_target, n)
        else:
            if targets is not None:
                raise InputError(
                    "this inverse was derived without dynamics (the observed-action case); "
                    "pass the observed actions as actions=..., or derive the inverse with "
                    "dynamics to use next states."
                )
            if actions is None:
                raise InputError(
                    f"actions are missing: pass the observed low-level actions, shape "
                    f"(N, {fm.n_action})" + (f" or (N, {fm.horizon}, {fm.n_action})."
                                              if fm.horizon > 1 else ".")
                )
            a = as_real_array(actions, "actions", expected=f"array of shape (N, {fm.n_action})")
            if a.ndim == 3:
                if a.shape[1:] != (fm.horizon, fm.n_action):
                    raise InputError(
                        f"actions must have shape (N, {fm.horizon}, {fm.n_action}), got "
                        f"{a.shape}."
                    )
                a = a.reshape(a.shape[0], -1)
            y = as_batch(a, "actions", fm.n_target, n)
        u0 = None if init is None else self._init(init, z, n)
        p = fm.layout.to_columns(params, n)
        g0, W = prior_terms(prior, prior_weight, n, fm.n_goal)
        if noise_variance is not None:
            noise_variance = real(noise_variance, "noise_variance", minimum=0.0)
        if not isinstance(return_covariance, bool | np.bool_):
            raise InputError(
                f"return_covariance must be True or False, got {return_covariance!r}."
            )
        batch = Batch(z=z, y=y.T, p=p, init=u0, prior=g0, prior_weight=W,
                      noise_variance=noise_variance,
                      return_covariance=bool(return_covariance))
        return batch


# How each method fills the goal directions the data do not determine.
_FREE_DIRECTIONS = {
    "analytic": "the least-norm goal is returned in the free directions",
    "regularised_analytic": "the free directions keep the starting goal (init)",
    "dual_lp": "the least-norm goal is returned in the free directions",
}


# What ``InverseResult.rank`` measures, per method.
_RANK_OF = {
    "dual_lp": "the goal's effect on the constraints tight at the observed action",
    "default": "the Jacobian of the target with respect to the goal",
}


# Methods that stop early by design (the paper's Adam recipes): their goals rarely meet the
# tolerance, which is no failure to report; their rank counts at every goal.
_EARLY_STOPPED = frozenset({"adam", "regularised_analytic"})

# Methods whose rank is taken at the recovered goal (not a property of the data alone): a
# rank deficiency at a goal that did not converge says where the solver stopped, not what
# the data determine.
_RANK_AT_GOAL = frozenset({"gauss_newton", "adam", "cem", "kkt"})


def warn_if_unidentifiable(result: InverseResult, n_goal: int) -> None:
    """At most one warning per kind of undetermined goal among a result's transitions.

    - did not converge (``ConvergenceWarning``): the goal neither reproduces the
      observation nor solves the fit (``InverseResult.converged``; not for the
      early-stopped ``adam`` and ``regularised_analytic``, which stop short of the
      tolerance by design);
    - not identifiable at the solution (``IdentifiabilityWarning``): the rank is below
      ``n_goal`` at a converged goal (for the analytic methods and ``dual_lp``, whose rank
      is the data's, at any goal);
    - set-valued (``IdentifiabilityWarning``): a converged goal's ``goal_range`` has a
      component of positive width;
    - non-unique (``IdentifiabilityWarning``): starts reached different goals of equal
      fit (``non_unique``).

    Each says how many transitions and what to do; a prior is the documented way to
    choose among goals that explain the data equally well. Called by ``Inverse.solve``
    (and once by ``relabel`` for all its chunks); the warnings point at the caller's
    caller.
    """
    n = len(result)
    if n == 0:
        return
    converged = np.asarray(result.converged, dtype=bool)
    rank = np.asarray(result.rank)
    failed = ~converged
    if failed.any() and result.method not in _EARLY_STOPPED:
        stuck = int(np.sum(failed & (rank == 0)))
        detail = (f"; the Jacobian vanishes at the returned goal of {stuck} of them (the "
                  "controller saturates there, so the solver had no direction to move)"
                  if stuck else "")
        warnings.warn(
            f"the inverse did not converge on {int(failed.sum())} of {n} transitions: their "
            f"goals neither reproduce the observations nor solve the fit (residuals up to "
            f"{_largest(result.residual, failed)}){detail}. Their goals are not solutions; "
            "pass starting goals (solve(..., init=array, or a function of the start "
            "states)), more starts (multistart='all', restarts= with finite lower=/upper= "
            "goal bounds) or bounds on the goal, or check that the data come from this "
            "controller; see InverseResult.converged.",
            ConvergenceWarning,
            stacklevel=3,
        )
    low = (rank >= 0) & (rank < n_goal)
    if result.method in _RANK_AT_GOAL and result.method not in _EARLY_STOPPED:
        low &= converged
    if low.any():
        worst = int(rank[low].min())
        free = _FREE_DIRECTIONS.get(
            result.method, "the free directions keep the starting goal (init)"
        )
        saturated = " (rank 0: the controller saturates, or ignores the goal, there)"
        warnings.warn(
            f"the data do not determine the goal of {int(low.sum())} of {n} transitions: "
            f"{_RANK_OF.get(result.method, _RANK_OF['default'])} has rank {worst} < "
            f"{n_goal} (n_goal) there, so other goals reproduce the observations equally "
            f"well and {free}{saturated if worst == 0 else ''}. Use fewer goal dimensions "
            "(a goal of width <= the rank, for instance only the components the controller "
            "acts on), or put a prior on the goal (solve(..., prior=g0, prior_weight=W), or "
            "relabel(..., prior=)); see InverseResult.rank.",
            IdentifiabilityWarning,
            stacklevel=3,
        )
    _warn_set_valued(result, converged, n)
    non_unique = np.asarray(result.non_unique, dtype=bool)
    if non_unique.any():
        warnings.warn(
            f"the goal of {int(non_unique.sum())} of {n} transitions is not unique: starts "
            "reached different goals that reproduce the observations equally well (for "
            "instance goals that differ in sign where the controller sees only their "
            "square), and the one returned is one of them. Put a prior on the goal to "
            "choose (solve(..., prior=g0), or relabel(..., prior=)); see "
            "InverseResult.non_unique.",
            IdentifiabilityWarning,
            stacklevel=3,
        )


def _largest(values: Any, rows: np.ndarray) -> str:
    v = np.asarray(values, dtype=float)[rows]
    v = v[np.isfinite(v)]
    return f"{float(v.max()):.3g}" if v.size else "inf"


def _warn_set_valued(result: InverseResult, converged: np.ndarray, n: int) -> None:
    """The set-valued category of ``warn_if_unidentifiable``, with the widest example."""
    if result.goal_range is None:
        return
    rng = np.asarray(result.goal_range, dtype=float)
    width = np.nan_to_num(rng[..., 1] - rng[..., 0], nan=0.0, posinf=np.inf)
    scale = 1.0 + np.abs(np.nan_to_num(np.asarray(result.goals, dtype=float)))
    wide = (width > 1e-6 * scale) & converged[:, None]
    rows = wide.any(axis=1)
    if not rows.any():
        return
    masked = np.where(wide, width, -1.0)
    i, k = np.unravel_index(int(np.argmax(masked)), masked.shape)
    lo, hi = rng[i, k]
    warnings.warn(
        f"the goal of {int(rows.sum())} of {n} transitions is set-valued: a constraint of "
        f"the controller is active (or the goal acts through a saturation), so a range of "
        f"goals gives the observed action; for instance, in transition {int(i)}, any goal "
        f"in [{lo:.4g}, {hi:.4g}] along component {int(k)} gives this action. The goal "
        "returned is one point of that range; put a prior on the goal to choose (solve("
        "..., prior=g0), or relabel(..., prior=)); see InverseResult.goal_range.",
        IdentifiabilityWarning,
        stacklevel=4,
    )


def _check_horizon(horizon: Any) -> int:
    return check_horizon(horizon, error=InverseError)


def _check_constants(policy: Any, dynamics: Any) -> None:
    """Refuse NaN/inf constants in the declarations, naming the one that holds them."""
    for label, decl in (("policy", policy), ("dynamics", dynamics)):
        if isinstance(decl, Sequence) and not isinstance(decl, str):
            seen: set[int] = set()
            for i, d in enumerate(decl):
                if id(d) not in seen:
                    seen.add(id(d))
                    check_finite_constants(d, f"{label}[{i}]")
        elif decl is not None:
            check_finite_constants(decl, label)


def derive_inverse(
    policy: ExplicitPolicy | ImplicitPolicy | Sequence[ExplicitPolicy],
    dynamics: Dynamics | Sequence[Dynamics] | None = None,
    horizon: int = 1,
    method: str = "auto",
    **options: Any,
) -> Inverse:
    """Derive a batched inverse of a low-level controller.

    Parameters
    ----------
    policy : ExplicitPolicy, sequence of ExplicitPolicy, or ImplicitPolicy
        The controller; a sequence gives one policy per low-level step (a finite-horizon
        LQR has one gain per step) and must have ``horizon`` entries.
    dynamics : Dynamics or sequence of Dynamics, optional
        With dynamics, goals are recovered from start and end states (the paper's
        Algorithm 2); without, from observed states and actions (Algorithm 3). A sequence
        gives one model per low-level step (for instance linearisations at each observed
        intermediate state, passed as differently named params).
    horizon : int
        Low-level steps per high-level step.
    method : str
        ``"auto"`` or one of ``METHODS``; a forced method that does not apply is refused
        with the reason.
    **options
        Fields of the method's settings dataclass (for instance ``ridge=``,
        ``covariance=``, ``lower=``/``upper=`` goal bounds, ``max_iterations=``).

    Returns
    -------
    Inverse
    """
    horizon = _check_horizon(horizon)
    if not isinstance(method, str) or method not in METHODS:
        raise InverseError(f"unknown method {method!r}; choose one of {list(METHODS)}.")
    _check_constants(policy, dynamics)
    first = policy[0] if isinstance(policy, Sequence) and policy else policy
    fmap: ForwardMap | ImplicitMap
    if isinstance(first, ImplicitPolicy):
        fmap = compose_implicit(policy, dynamics, horizon)
    else:
        fmap = compose(policy, dynamics, horizon)
    chosen = choose_method(fmap, method)
    return Inverse(fmap, chosen(fmap, chosen.make_settings(options)))


def choose_method(fmap: ForwardMap | ImplicitMap, method: str) -> type[InverseMethod]:
    """The registered method for ``fmap``: ``method`` (the first of that name that applies)
    or, for ``"auto"``, the first ``auto`` method that applies; refused with the reasons."""
    kind = "implicit" if fmap.implicit else "explicit"
    if method == "auto":
        candidates = [m for m in registry() if m.auto and m.controllers == kind]
    else:
        candidates = [m for m in registry() if m.name == method]
    reasons: dict[str, str] = {}
    for m in candidates:
        reason = m.applies_to(fmap)
        if reason is None:
            return m
        reasons.setdefault(m.name, reason)  # a name's first (most general) reason
    if method != "auto":
        raise MethodNotApplicableError(
            f"method={method!r} does not apply: {reasons[method]}."
        )
    raise MethodNotApplicableError(
        "no inverse method applies to this controller: "
        + "; ".join(f"method={name!r} does not apply: {why}" for name, why in reasons.items())
        + "."
    )
