"""Calibrating a controller from its logs: shared parameters estimated with every goal.

OHIO inverts a controller that is known exactly. ``calibrate`` estimates the constants
``theta`` that the user knows only in form (gains, cost weights, unit costs), declared as
``params=`` symbols of the policy or the dynamics, from the same logged transitions,
together with each transition's latent goal.

- Explicit and ``kkt`` controllers: separable least squares (variable projection). For a
  given ``theta`` the goals are the batched inverse of ``derive_inverse`` (``theta``
  filled in as a param of every transition); the outer Levenberg-Marquardt on ``theta``
  uses the reduced Jacobian of the implicit-function theorem, ``J_r = (I - J_u J_u^+)
  J_theta`` per transition (the residual's Jacobian with respect to ``theta`` projected
  off the goal directions, Kaufman's form), evaluated by one batched CasADi map and
  contracted over the dataset with ``einsum``.
- LP controllers (``dual_lp``): the inverse LP with latent goals. Goals for the current
  cost come from ``dual_lp``; the cost is then the solution of one sparse LP (HiGHS)
  over ``theta`` and every transition's dual certificate that minimises the summed
  duality gap; the two alternate until ``theta`` settles.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .._batch import BatchedFunction, ParamLayout
from .._validation import as_real_array, positive_int, real
from ..errors import IdentifiabilityWarning, InputError
from .contract import Batch
from .derive import Inverse, derive_inverse
from .priors import whitener
from .result import InverseResult

__all__ = ["calibrate", "CalibrationResult", "CalibratedInverse", "LOSSES"]

LOSSES = ("linear", "huber", "cauchy")

# Singular values of the column-scaled reduced Jacobian at or below this fraction of its
# largest one are unidentified directions of theta. The reduced Jacobian comes from goals
# solved to about 1e-12 relative accuracy, so directions the data truly leave free sit far
# below this and weakly identified ones well above it.
THETA_RANK_RTOL = 1e-7
# Coefficients of an unidentified direction below this (the direction has unit length)
# are left out of its name.
DIRECTION_ATOL = 1e-3
# Default robust-loss threshold: this multiple of the median residual norm.
ROBUST_SCALE_FACTOR = 2.0
# A goal is a stationary point of its fit when ``|J_u^T r| <= this * |J_u|_F |r|`` or it
# fits, ``|r| <= this * (1 + |y|)``; only such rows enter the outer fit (the reduced
# Jacobian assumes it).
INNER_STATIONARY_RTOL = 1e-6
# Levenberg-Marquardt damping schedule on theta.
DAMPING_INITIAL = 1e-3
DAMPING_DECREASE = 0.3
DAMPING_INCREASE = 8.0
DAMPING_MAX = 1e12
# Relative cost decrease of an accepted step below which the outer iteration has settled.
COST_RTOL = 1e-12
# A point where no step is accepted is stationary when the Gauss-Newton step would lower
# the cost by at most this fraction of it.
STATIONARY_GAIN = 1e-6


@dataclass(frozen=True, repr=False)
class CalibrationResult:
    """The calibrated parameters, their uncertainty and identifiability, and the goals.

    Attributes
    ----------
    names : tuple of str
        One name per scalar parameter: the symbol's name, indexed (``k[0]``, ``K[1,0]``)
        for vector and matrix symbols (column-major, as CasADi stores them).
    theta : (n_theta,) ndarray
        The estimate. Along unidentified directions it keeps its ``initial`` value (or the
        prior's where a prior is given).
    theta_std : (n_theta,) ndarray
        Laplace standard deviation, ``sqrt(diag(covariance))``; ``inf`` for components
        with weight on an unidentified direction. NaN for LP controllers (see
        ``theta_range``).
    covariance : (n_theta, n_theta) ndarray or None
        ``sigma^2 (J_r^T W J_r + P^T P)^+`` with ``J_r`` the stacked reduced Jacobian,
        ``W`` the robust weights and ``P`` the prior weight; ``inf`` on the diagonal and 0
        elsewhere in the rows of components touched by an unidentified direction. None for
        LPs.
    rank : int
        Numerical rank of the column-scaled reduced Jacobian (LP: the dimension of the
        consistent set's span is not computed; the rank is ``n_theta - 1`` after the scale
        is normalised, or lower where ``theta_range`` has free components).
    unidentified : tuple of str
        The directions of ``theta`` the data do not determine, each as a unit
        combination of the parameter names (``"0.707*q + 0.707*r"``: a common scale).
    null_space : (n_theta, n_theta - rank) ndarray
        The same directions as unit column vectors.
    theta_range : (n_theta, 2) ndarray or None
        LP controllers only: the interval of each component over the set of costs (under
        the normalisation) that make every observed action optimal for its goal, within
        the tolerance of the summed duality gap. Observed vertex solutions determine a
        polyhedral set of costs, never a point.
    goals : InverseResult
        The goals of every transition under ``theta`` (the inverse's own result).
    residuals : (N, n_residual) ndarray
        What the calibrated controller misses per transition: predicted minus observed
        target (``(N, n_target)``, whitened where the inverse weights its fit); for LPs
        ``(N, 1)``, the inverse LP's residual (violation plus relative duality gap).
    weights : (N,) ndarray
        The robust loss's weights at the solution (1 for ``loss="linear"``), 0 for rows
        left out of the fit: a residual that is not finite, a goal that is not a
        stationary point of its own fit (``INNER_STATIONARY_RTOL``: the reduced Jacobian
        does not hold there), or one the inverse does not count as converged
        (``InverseResult.converged``: for instance a residual far above the batch's noise,
        a wrong local minimum).
    noise_variance : float
        ``sigma^2``: the one given, else ``sum w |r|^2 / dof`` with ``dof = K n_target -
        sum rank(J_u) - rank`` over the ``K`` windows in the fit (``weights > 0``; NaN
        where no degree of freedom is left; LP: NaN). Under a robust loss the covariance
        is the weighted least-squares one at the final weights, an approximation.
    cost : float
        The final objective, ``sum w |r|^2 + |P (theta - theta0)|^2`` (LP: the summed
        duality gap).
    converged : bool
        Whether the outer iteration stopped on a settled cost or a short step (not on the
        iteration limit or a failed step).
    iterations : int
        Outer iterations taken.
    message : str
        Why the iteration stopped.
    method : str
        ``"variable_projection"`` or ``"inverse_lp"``.
    inverse : CalibratedInverse
        The inverse of the controller with ``theta`` fixed: relabelling for the
        calibrated controller is ``relabel(trajectories, result.inverse)``.
    """

    names: tuple[str, ...]
    theta: np.ndarray
    theta_std: np.ndarray
    covariance: np.ndarray | None
    rank: int
    unidentified: tuple[str, ...]
    null_space: np.ndarray
    theta_range: np.ndarray | None
    goals: InverseResult
    residuals: np.ndarray
    weights: np.ndarray
    noise_variance: float
    cost: float
    converged: bool
    iterations: int
    message: str
    method: str
    inverse: CalibratedInverse

    @property
    def values(self) -> dict[str, float]:
        """``theta`` by name."""
        return {nm: float(v) for nm, v in zip(self.names, self.theta, strict=True)}

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable summary (no per-transition arrays but counts)."""

        def num(x: Any) -> Any:
            x = float(x)
            return x if np.isfinite(x) else str(x)

        out: dict[str, Any] = {
            "method": self.method,
            "names": list(self.names),
            "theta": [num(v) for v in self.theta],
            "theta_std": [num(v) for v in self.theta_std],
            "covariance": (None if self.covariance is None
                           else [[num(v) for v in row] for row in self.covariance]),
            "rank": self.rank,
            "unidentified": list(self.unidentified),
            "theta_range": (None if self.theta_range is None
                            else [[num(v) for v in row] for row in self.theta_range]),
            "noise_variance": num(self.noise_variance),
            "cost": num(self.cost),
            "converged": self.converged,
            "iterations": self.iterations,
            "message": self.message,
            "transitions": len(self.goals),
            "goals_converged": int(np.sum(self.goals.converged)),
            "inverse": self.inverse.describe(),
        }
        return out

    def summary(self) -> str:
        """One line per parameter, ``name = value ± std``, then rank and directions."""
        lines = []
        for i, nm in enumerate(self.names):
            if self.theta_range is not None:
                lo, hi = self.theta_range[i]
                lines.append(f"{nm} = {self.theta[i]:.6g}  (consistent range "
                             f"[{lo:.6g}, {hi:.6g}])")
            else:
                lines.append(f"{nm} = {self.theta[i]:.6g} ± {self.theta_std[i]:.3g}")
        lines.append(f"rank {self.rank} of {len(self.names)}"
                     + (f"; unidentified: {', '.join(self.unidentified)}"
                        if self.unidentified else ""))
        lines.append(f"{self.method}: {self.message} after {self.iterations} iterations; "
                     f"goals converged {int(np.sum(self.goals.converged))}/{len(self.goals)}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        vals = ", ".join(f"{nm}={v:.4g}" for nm, v in zip(self.names, self.theta, strict=True))
        return (f"CalibrationResult({vals}; rank {self.rank}/{len(self.names)}, "
                f"converged={self.converged}, N={len(self.goals)})")


class CalibratedInverse(Inverse):
    """An ``Inverse`` whose calibrated params are fixed: ``solve`` and ``forward`` take only
    the params that stay per transition (``param_names``), the calibrated ones filled in.

    Everything else is the wrapped inverse's (method, settings, horizon); ``describe``
    adds the calibrated values under ``"calibrated"``.
    """

    def __init__(self, base: Inverse, theta_index: Sequence[int], values: Sequence[Any]
                 ) -> None:
        super().__init__(base._fmap, base._impl)
        syms = base._fmap.layout.symbols
        self._theta_index = tuple(int(i) for i in theta_index)
        self._values = tuple(np.asarray(v, dtype=float).reshape(syms[i].shape)
                             for i, v in zip(self._theta_index, values, strict=True))
        self._known = ParamLayout(tuple(s for i, s in enumerate(syms)
                                        if i not in self._theta_index))

    @property
    def param_names(self) -> tuple[str, ...]:
        """Names of the params still given per transition, in the order ``solve`` takes."""
        return self._known.names

    @property
    def calibrated(self) -> dict[str, np.ndarray]:
        """The fixed values by param name."""
        names = self._fmap.layout.names
        return {names[i]: v for i, v in zip(self._theta_index, self._values, strict=True)}

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["calibrated"] = {k: np.asarray(v).tolist() for k, v in self.calibrated.items()}
        return d

    def __repr__(self) -> str:
        return super().__repr__()[:-1] + f", calibrated={sorted(self.calibrated)})"

    def _full_params(self, params: Any, n: int) -> dict[str, np.ndarray] | None:
        """The full layout's params by name: the given known ones and the fixed ones."""
        layout = self._fmap.layout
        if not layout.symbols:
            return None
        blocks = self._known.to_columns(params, n)
        out: dict[str, np.ndarray] = {}
        for nm, (r, c), b in zip(self._known.names, self._known.shapes, blocks, strict=True):
            out[nm] = b.reshape(r, n, c).transpose(1, 0, 2)
        for i, v in zip(self._theta_index, self._values, strict=True):
            out[layout.names[i]] = np.broadcast_to(v, (n, *v.shape))
        return out

    def forward(self, states: Any, goals: Any, *, params: Any = None) -> np.ndarray:
        n = self._states(states).shape[1]
        return super().forward(states, goals, params=self._full_params(params, n))

    def _batch(self, states: Any, targets: Any, actions: Any, params: Any, init: Any,
               prior: Any, prior_weight: Any, noise_variance: Any,
               return_covariance: Any) -> Batch:
        n = self._states(states).shape[1]
        return super()._batch(states, targets, actions, self._full_params(params, n), init,
                              prior, prior_weight, noise_variance, return_covariance)


@dataclass(frozen=True)
class _Theta:
    """Where theta sits in the layout: indices, shapes, scalar names, flat slices."""

    index: tuple[int, ...]
    shapes: tuple[tuple[int, int], ...]
    names: tuple[str, ...]

    @property
    def size(self) -> int:
        return len(self.names)

    def split(self, theta: np.ndarray) -> list[np.ndarray]:
        """Flat ``theta`` -> one ``(r, c)`` matrix per symbol (column-major)."""
        out, start = [], 0
        for r, c in self.shapes:
            out.append(theta[start:start + r * c].reshape((r, c), order="F"))
            start += r * c
        return out


def _resolve_parameters(parameters: Any, inverse: Inverse) -> _Theta:
    layout = inverse._fmap.layout
    if parameters is None or isinstance(parameters, str | ca.SX | ca.MX):
        parameters = [] if parameters is None else [parameters]
    items = list(parameters)
    if not items:
        raise InputError(
            "parameters is empty; pass the params symbols (or their names) of the policy or "
            "dynamics to calibrate, e.g. parameters=[k_p, k_d]."
        )
    index: list[int] = []
    for item in items:
        found = None
        for i, s in enumerate(layout.symbols):
            if isinstance(item, str):
                if layout.names[i] == item:
                    found = i
            elif type(item) is type(s) and item.shape == s.shape and ca.is_equal(item, s):
                found = i
        if found is None:
            what = item if isinstance(item, str) else str(item)
            raise InputError(
                f"parameter {what!r} is not a params symbol of the policy or dynamics (their "
                f"params are {list(layout.names)}); declare it with params=[...] in the "
                f"ExplicitPolicy, ImplicitPolicy or Dynamics it enters."
            )
        if found in index:
            raise InputError(f"parameter {layout.names[found]!r} is listed twice.")
        index.append(found)
    shapes = tuple(layout.shapes[i] for i in index)
    names: list[str] = []
    for i, (r, c) in zip(index, shapes, strict=True):
        nm = layout.names[i]
        if r * c == 1:
            names.append(nm)
        elif c == 1:
            names.extend(f"{nm}[{k}]" for k in range(r))
        else:
            names.extend(f"{nm}[{k % r},{k // r}]" for k in range(r * c))
    return _Theta(tuple(index), shapes, tuple(names))


def _flat_vector(value: Any, theta: _Theta, name: str, layout_names: Sequence[str],
                 default: float | None = None) -> np.ndarray:
    """A ``(n_theta,)`` vector from an array, a scalar or a dict by (symbol) name."""
    n = theta.size
    if value is None:
        if default is None:
            raise InputError(
                f"{name} is missing: give the starting values of {list(theta.names)}, as an "
                f"array of shape ({n},) or a dict by name."
            )
        return np.full(n, default)
    if isinstance(value, Mapping):
        parts = []
        syms = [layout_names[i] for i in theta.index]
        unknown = [k for k in value if k not in syms and k not in theta.names]
        if unknown:
            raise InputError(f"{name} has unknown name(s) {unknown}; the parameters are "
                             f"{syms}.")
        start = 0
        for sym, (r, c) in zip(syms, theta.shapes, strict=True):
            if sym in value:
                arr = as_real_array(value[sym], f"{name}[{sym!r}]")
                if arr.size == 1 and r * c > 1:
                    arr = np.full(r * c, float(arr.reshape(-1)[0]))
                if arr.size != r * c:
                    raise InputError(f"{name}[{sym!r}] has {arr.size} values but {sym!r} has "
                                     f"{r * c}.")
                parts.append(arr.reshape((r, c)).reshape(-1, order="F")
                             if arr.ndim == 2 else arr.reshape(-1))
            else:
                names = theta.names[start:start + r * c]
                missing = [k for k in names if k not in value]
                if missing:
                    raise InputError(f"{name} misses {missing}; give every parameter a value.")
                parts.append(np.array([float(value[k]) for k in names]))
            start += r * c
        out = np.concatenate(parts).astype(float)
    else:
        out = as_real_array(value, name, expected=f"array of shape ({n},)")
        out = np.broadcast_to(out, (n,)).astype(float) if out.ndim == 0 else out.reshape(-1)
        if out.shape != (n,):
            raise InputError(f"{name} must have shape ({n},) (one value per parameter "
                             f"{list(theta.names)}), got {np.shape(value)}.")
    if np.any(np.isnan(out)):
        raise InputError(f"{name} contains NaN.")
    return out


def _data_fields(data: Any) -> dict[str, Any]:
    if not isinstance(data, Mapping):
        raise InputError(
            f"data must be a mapping with 'states' and 'targets' (with dynamics) or "
            f"'actions' (without), optionally 'params' (the known per-transition params) "
            f"and 'init' (starting goals), got {type(data).__name__}."
        )
    allowed = ("states", "targets", "actions", "params", "init")
    unknown = [k for k in data if k not in allowed]
    if unknown or "states" not in data:
        raise InputError(f"data must have 'states' and may have {list(allowed[1:])}; got keys "
                         f"{list(data)}.")
    return dict(data)


def _robust_weights(norms: np.ndarray, loss: str, scale: float | None) -> np.ndarray:
    """IRLS weights of the per-transition residual norms (0 where not finite)."""
    finite = np.isfinite(norms)
    w = finite.astype(float)
    if loss == "linear" or not finite.any():
        return w
    k = scale if scale is not None else ROBUST_SCALE_FACTOR * float(np.median(norms[finite]))
    if k <= 0:
        return w
    rho = np.where(finite, norms, 0.0) / k
    if loss == "huber":
        w = np.where(rho <= 1.0, 1.0, 1.0 / np.maximum(rho, 1e-300))
    else:  # cauchy
        w = 1.0 / (1.0 + rho * rho)
    return np.where(finite, w, 0.0)


def _name_direction(v: np.ndarray, names: Sequence[str]) -> str:
    v = v / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if v[k] < 0:
        v = -v
    terms = [(abs(c), f"{c:.3g}*{nm}") for c, nm in zip(v, names, strict=True)
             if abs(c) >= DIRECTION_ATOL]
    terms.sort(key=lambda t: -t[0])
    return " + ".join(t[1] for t in terms).replace("+ -", "- ")


def _identifiability(M: np.ndarray, P: np.ndarray | None
                     ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Rank and null space of the stacked ``M`` (column-scaled), and the precision's
    pseudo-inverse with ``P`` rows added; returns ``(rank, null (n, k), C, free)`` where
    ``free`` marks components with weight on directions neither data nor prior fix."""
    n = M.shape[1]
    col = np.linalg.norm(M, axis=0)
    scale = np.where(col > 0, col, 1.0)
    R = np.asarray(np.linalg.qr(M / scale, mode="r")) if M.shape[0] >= n else M / scale
    sv, vt = np.linalg.svd(R, full_matrices=True)[1:]
    sv_full = np.zeros(n)
    sv_full[: sv.size] = sv
    top = sv_full.max() if sv_full.size else 0.0
    good = sv_full > THETA_RANK_RTOL * top if top > 0 else np.zeros(n, dtype=bool)
    good &= np.concatenate([np.ones(sv.size, dtype=bool), np.zeros(n - sv.size, dtype=bool)])
    rank = int(good.sum())
    null = (vt[~good].T / scale[:, None])
    if null.size:
        null = null / np.linalg.norm(null, axis=0, keepdims=True)
    # The precision (data plus prior) in scaled coordinates, and its pseudo-inverse.
    A = (R.T @ R) if M.shape[0] >= n else (M / scale).T @ (M / scale)
    if P is not None:
        Ps = P / scale
        A = A + Ps.T @ Ps
    vals, vecs = np.linalg.eigh(A)
    ok = vals > (THETA_RANK_RTOL ** 2) * max(float(vals.max(initial=0.0)), 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, vals, 1.0), 0.0)
    C = (vecs * inv) @ vecs.T / np.outer(scale, scale)
    free = np.einsum("jm,m->j", vecs * vecs, (~ok).astype(float)) > 1e-12
    return rank, null, C, free


def calibrate(
    policy: Any,
    dynamics: Any = None,
    data: Any = None,
    *,
    parameters: Any,
    initial: Any,
    horizon: int = 1,
    method: str = "auto",
    lower: Any = None,
    upper: Any = None,
    prior: Any = None,
    prior_weight: Any = None,
    loss: str = "linear",
    loss_scale: float | None = None,
    noise_variance: float | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
    options: Mapping[str, Any] | None = None,
) -> CalibrationResult:
    """Estimate parameters shared by all transitions together with every transition's goal.

    The parameters ``theta`` are ``params=`` symbols of the policy or dynamics (as known
    per-transition quantities are), here unknown and the same for every transition. The
    estimate minimises ``sum_i w_i |f(s_i, g_i, theta) - y_i|^2 + |P (theta - theta0)|^2``
    over ``theta`` and all goals ``g_i`` (explicit and ``kkt`` controllers), or the summed
    duality gap of the inverse LP (``dual_lp`` controllers, see below).

    Explicit and ``kkt`` controllers: variable projection. For each ``theta`` the goals
    are the controller's batched inverse (``derive_inverse(..., method=method,
    **options)``, warm-started from the previous goals; during the outer iterations
    without its multi-start and CEM fallback unless ``options`` sets them, and with them
    once more at the estimate, the iteration resuming where they find better goals); the
    outer Levenberg-Marquardt step on ``theta`` uses the reduced Jacobian ``J_r = (I - J_u
    J_u^+) J_theta`` of each transition (the implicit-function theorem: the goals move
    with ``theta`` to keep the fit stationary), projected onto ``lower``/``upper``. Windows
    whose goal the inverse does not count as converged (``InverseResult.converged``: a
    residual far above the batch's noise, a wrong local minimum) or that is not a
    stationary point of its fit are left out of the fit (``CalibrationResult.weights``
    0), whatever the ``loss``.
    Directions of ``theta`` the reduced Jacobian does not see (an LQR's common cost
    scale) are reported in ``unidentified`` and keep their starting value; an
    ``IdentifiabilityWarning`` says so. Goal bounds of the inverse are not part of the
    projection: a goal held at its bound counts as free.

    LP controllers: the cost vector may depend on ``theta`` (affinely; ``theta`` may not
    enter the constraints). Goals for the current cost come from ``dual_lp``; then one
    sparse LP over ``theta`` and every transition's dual certificate minimises the summed
    duality gap with the goals fixed; the two alternate until ``theta`` settles. A cost
    scale is never identifiable from optimal actions: ``theta`` is normalised to the sum
    of ``initial`` (which must not be 0). Observed vertex solutions determine a polyhedral
    set of costs rather than a point: ``theta`` is the point of that set nearest ``prior``
    (else ``initial``) in the L1 norm, and ``theta_range`` gives each component's range.
    ``loss``, ``noise_variance`` and ``prior_weight`` do not apply there.

    Parameters
    ----------
    policy, dynamics, horizon, method
        As for ``derive_inverse``; ``theta``'s symbols must be among their params.
    data : mapping
        ``states`` and ``targets`` (with dynamics) or ``actions`` (without), as
        ``Inverse.solve`` takes them; ``params`` the params that stay per transition
        (array in the order of ``CalibrationResult.inverse.param_names``, or a dict by
        name); ``init`` starting goals.
    parameters : sequence of casadi symbols or names
        The params to calibrate, in the order of ``theta`` (vector and matrix symbols
        contribute all their entries, column-major).
    initial : (n_theta,) array or dict by name
        Starting values.
    lower, upper : scalar, (n_theta,) array or dict, optional
        Bounds on ``theta``; steps are projected onto the box.
    prior, prior_weight : optional
        A Gaussian prior as the penalty ``|P (theta - prior)|^2``; ``prior_weight`` is a
        scalar, an ``(n_theta,)`` diagonal or an ``(n_theta, n_theta)`` matrix (default 1).
        In the residual's units: ``P = sigma / prior_std`` is a prior of standard
        deviation ``prior_std`` under noise ``sigma``.
    loss : {"linear", "huber", "cauchy"}
        ``"huber"`` and ``"cauchy"`` down-weight transitions whose residual norm is beyond
        ``loss_scale`` (default ``ROBUST_SCALE_FACTOR`` (2) times the median residual norm,
        re-estimated each iteration), by iteratively reweighted least squares: for
        outlier windows (a controller switch, a reset inside the window).
    noise_variance : float, optional
        A known ``sigma^2`` of the targets for the covariance; estimated by default.
    max_iterations : int
        Outer iterations at most (LP: alternations).
    tolerance : float
        The outer iteration stops when an accepted step is shorter than ``tolerance *
        (1 + |theta|)`` or lowers the cost by less than ``COST_RTOL`` relative, or the
        cost is below ``tolerance^2`` times the targets' squared norm.
    options : mapping, optional
        Options of ``derive_inverse`` (goal bounds, ``max_iterations``, ``covariance``, ...).

    Returns
    -------
    CalibrationResult
    """
    fields = _data_fields(data)
    opts = dict(options or {})
    inverse = derive_inverse(policy, dynamics, horizon=horizon, method=method, **opts)
    theta_spec = _resolve_parameters(parameters, inverse)
    names = inverse._fmap.layout.names
    theta0 = _flat_vector(initial, theta_spec, "initial", names)
    lo = _flat_vector(lower, theta_spec, "lower", names, default=-np.inf)
    hi = _flat_vector(upper, theta_spec, "upper", names, default=np.inf)
    if np.any(lo > hi):
        raise InputError(f"lower must be <= upper for every parameter, got {lo} and {hi}.")
    if np.any(theta0 < lo) or np.any(theta0 > hi):
        raise InputError("initial must lie within lower and upper.")
    if loss not in LOSSES:
        raise InputError(f"loss must be one of {list(LOSSES)}, got {loss!r}.")
    scale = None if loss_scale is None else real(loss_scale, "loss_scale", minimum=0.0)
    var = None if noise_variance is None else real(noise_variance, "noise_variance",
                                                         minimum=0.0)
    iters = positive_int(max_iterations, "max_iterations")
    tol = real(tolerance, "tolerance", minimum=0.0)
    g0 = None if prior is None else _flat_vector(prior, theta_spec, "prior", names)
    P = _prior_matrix(prior_weight, theta_spec.size, g0 is not None)
    wrap = CalibratedInverse(inverse, theta_spec.index, theta_spec.split(theta0))
    batch = wrap._batch(fields["states"], fields.get("targets"), fields.get("actions"),
                        fields.get("params"), fields.get("init"), None, None, None, False)
    if inverse.method == "dual_lp":
        given = [k for k, v in (("loss", loss != "linear"), ("loss_scale", scale is not None),
                                ("noise_variance", var is not None),
                                ("prior_weight", prior_weight is not None)) if v]
        if given:
            raise InputError(
                f"{', '.join(given)} do(es) not apply to an LP controller: its costs come "
                f"from the summed duality gap, not a least-squares fit; drop them (a prior= "
                f"picks the point of the consistent set nearest it in L1)."
            )
        return _lp_result(inverse, theta_spec, batch, theta0, lo, hi, g0, iters, tol)
    fast = inverse
    if inverse.method in ("gauss_newton", "kkt"):
        quick = {"multistart": "off", "fallback": None}
        quick.update(opts)
        fast = derive_inverse(policy, dynamics, horizon=horizon, method=inverse.method,
                              **quick)
    problem = _Projection(inverse, fast, theta_spec, batch)
    return problem.run(theta0, lo, hi, g0, P, loss, scale, var, iters, tol)


def _lp_result(inverse: Inverse, theta: _Theta, batch: Batch, theta0: np.ndarray,
               lo: np.ndarray, hi: np.ndarray, g0: np.ndarray | None, iters: int,
               tol: float) -> CalibrationResult:
    """The LP path (``calibrate_lp``) as a ``CalibrationResult``."""
    from .calibrate_lp import calibrate_lp

    found = calibrate_lp(inverse, theta.index, theta.split, batch, theta0, lo, hi, g0,
                         iters, tol)
    th, ranges, k = found.theta, found.theta_range, theta.size
    # The scale is normalised away; components the data leave unbounded (within the
    # bounds given) are the other unidentified directions.
    free = ~np.isfinite(ranges[:, 1] - ranges[:, 0])
    unidentified = ("common scale (normalised: the sum of theta is that of initial)",) + tuple(
        f"{nm} (unbounded by the data)" for j, nm in enumerate(theta.names) if free[j])
    null = np.hstack([th[:, None] / max(float(np.linalg.norm(th)), 1e-300),
                      np.eye(k)[:, free]])
    res = found.goals
    return CalibrationResult(
        names=theta.names, theta=th, theta_std=np.full(k, np.nan), covariance=None,
        rank=int(max(k - 1 - int(free.sum()), 0)), unidentified=unidentified,
        null_space=null, theta_range=ranges, goals=res,
        residuals=np.asarray(res.residual, dtype=float)[:, None],
        weights=np.ones(batch.n), noise_variance=float("nan"), cost=found.gap,
        converged=found.converged, iterations=found.iterations, message=found.message,
        method="inverse_lp",
        inverse=CalibratedInverse(inverse, theta.index, theta.split(th)),
    )


def _prior_matrix(weight: Any, n: int, has_prior: bool) -> np.ndarray | None:
    if not has_prior:
        if weight is not None:
            raise InputError("prior_weight was given without prior; pass prior= as well.")
        return None
    W = as_real_array(1.0 if weight is None else weight, "prior_weight")
    if W.ndim == 0 or W.shape == (n,):
        if np.any(W < 0):
            raise InputError("prior_weight must be >= 0.")
        return np.diag(np.broadcast_to(W, (n,)).astype(float))
    if W.shape != (n, n) or not np.all(np.isfinite(W)):
        raise InputError(f"prior_weight must be a scalar, ({n},) or ({n}, {n}), got "
                         f"{W.shape}.")
    return W.astype(float)


class _Projection:
    """Variable projection on theta: inner batched inverse, outer Levenberg-Marquardt."""

    def __init__(self, inverse: Inverse, fast: Inverse, theta: _Theta, batch: Batch) -> None:
        self.stationary = np.ones(batch.n, dtype=bool)
        self.sensitivity = np.zeros((batch.n, inverse.n_goal, theta.size))
        self.inverse = inverse
        self.fast = fast
        self.theta = theta
        self.batch = batch
        fm: Any = inverse._fmap
        self.implicit = bool(fm.implicit)
        cfm: Any = fm.casadi if self.implicit else fm
        jt = ca.horzcat(*[ca.jacobian(cfm.y, cfm.p[i]) for i in theta.index])
        f = ca.Function("g_theta", [cfm.z, cfm.u, *cfm.p], [cfm.y, cfm.jacobian, jt])
        self.jac = BatchedFunction(f, 1 if self.implicit else None)
        self.Lt = whitener(getattr(inverse.settings, "covariance", None), fm.n_target)

    def _batch_at(self, theta: np.ndarray, goals: np.ndarray | None) -> Batch:
        p = list(self.batch.p)
        n = self.batch.n
        for i, v in zip(self.theta.index, self.theta.split(theta), strict=True):
            p[i] = np.tile(v, (1, n))
        init = goals if goals is not None else self.batch.init
        if init is not None:
            init = np.where(np.isfinite(init), init, 0.0)
        return dataclasses.replace(self.batch, p=p, init=init)

    def goals(self, theta: np.ndarray, goals: np.ndarray | None, robust: bool = False
              ) -> tuple[InverseResult, Batch]:
        """The goals under ``theta`` (warm-started at ``goals``): by the fast inverse, or by
        the user's own (``robust``: its multi-start and fallback where it has them)."""
        b = self._batch_at(theta, goals)
        inv = self.inverse if robust else self.fast
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", IdentifiabilityWarning)
            if self.implicit:
                from ..declarations.forward import solver_output

                with solver_output("calibrate"):
                    res = inv._impl.solve(b)
            else:
                res = inv._impl.solve(b)
        return res, b

    def residual(self, b: Batch, goals: np.ndarray) -> np.ndarray:
        u = np.where(np.isfinite(goals), goals, 0.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # failed rows: NaN, dropped
            r = self.inverse._impl.forward(b.z, u, b.p) - b.y.T
        r = np.where(np.isfinite(goals).all(axis=1)[:, None], r, np.nan)
        return r if self.Lt is None else r @ self.Lt.T

    def _keep_better(self, res: InverseResult, b: Batch, previous: np.ndarray
                     ) -> tuple[InverseResult, np.ndarray]:
        """Per row, the better of the re-solved goal and its warm start (the previous goal
        moved along its sensitivity) under the new theta: both are candidates of the inner
        minimum, so the outer cost is never judged by an inner solve that stopped short."""
        r_new = self.residual(b, res.goals)
        r_old = self.residual(b, previous)
        c_new = np.sum(np.nan_to_num(r_new, nan=np.inf) ** 2, axis=1)
        c_old = np.sum(np.nan_to_num(r_old, nan=np.inf) ** 2, axis=1)
        old = c_old < c_new
        if not old.any():
            return res, r_new
        goals = np.where(old[:, None], previous, res.goals)
        r = np.where(old[:, None], r_old, r_new)
        return dataclasses.replace(res, goals=goals, residual=np.where(
            old, np.linalg.norm(r, axis=1), res.residual)), r

    def linearise(self, b: Batch, res: InverseResult
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Residual ``(N, ny)``, goal Jacobian ``(N, ny, nu)``, reduced Jacobian ``(N, ny, k)``
        at the goals of ``res``; sets ``stationary``, the rows that enter the outer fit."""
        goals = res.goals
        u = np.where(np.isfinite(goals), goals, 0.0)
        if self.implicit:
            from ..declarations.forward import solver_output

            with solver_output("calibrate"):
                y, Ju, Jt = self.jac(b.z, u.T, *b.p)
        else:
            y, Ju, Jt = self.jac(b.z, u.T, *b.p)
        n, ny, nu, k = b.n, b.y.shape[0], u.shape[1], self.theta.size
        r = (y - b.y).T
        Ju = Ju.reshape(ny, n, nu).transpose(1, 0, 2)
        Jt = Jt.reshape(ny, n, k).transpose(1, 0, 2)
        if self.Lt is not None:
            r = r @ self.Lt.T
            Ju = np.einsum("ij,njk->nik", self.Lt, Ju)
            Jt = np.einsum("ij,njk->nik", self.Lt, Jt)
        bad = ~(np.isfinite(goals).all(axis=1) & np.isfinite(r).all(axis=1)
                & np.isfinite(Ju).all(axis=(1, 2)) & np.isfinite(Jt).all(axis=(1, 2)))
        r[bad] = np.nan
        Ju[bad] = 0.0
        Jt[bad] = 0.0
        # Project J_theta off the goal directions: J_r = J_theta - J_u J_u^+ J_theta; the
        # goals' own sensitivity dg*/dtheta = -J_u^+ J_theta predicts the next warm start.
        sens = -(np.linalg.pinv(Ju, rcond=1e-10) @ Jt)
        Jr = Jt + Ju @ sens
        self.sensitivity = sens
        # Rows whose goal is not a stationary point of its fit (the inner solve stopped
        # short) break the implicit-function theorem that J_r rests on, and rows the
        # inverse does not count as converged (a wrong local minimum, a goal lost on a
        # saturated plateau: a residual far above the batch's noise) would pull theta
        # toward explaining them: both stay out of the outer fit.
        grad = np.linalg.norm(np.einsum("nij,ni->nj", Ju, np.nan_to_num(r)), axis=1)
        scale = np.linalg.norm(Ju.reshape(n, -1), axis=1) * np.linalg.norm(
            np.nan_to_num(r), axis=1)
        rn = np.linalg.norm(np.nan_to_num(r), axis=1)
        exact = rn <= INNER_STATIONARY_RTOL * (1.0 + np.linalg.norm(b.y, axis=0))
        self.stationary = (~bad & ((grad <= INNER_STATIONARY_RTOL * scale) | exact)
                           & np.asarray(res.converged, dtype=bool))
        return r, Ju, Jr

    def run(self, theta0: np.ndarray, lo: np.ndarray, hi: np.ndarray, g0: np.ndarray | None,
            P: np.ndarray | None, loss: str, scale: float | None, var: float | None,
            iters: int, tol: float) -> CalibrationResult:
        # The outer iterations run on the fast inverse, warm-started from the previous
        # goals (rows whose goal is not stationary stay out of the fit meanwhile); at the
        # estimate the user's inverse (with its multi-start and fallback) solves again,
        # and where it finds goals of a lower fit the iteration resumes from them.
        res, b = self.goals(theta0, None)
        state = self._iterate(theta0, res, b, lo, hi, g0, P, loss, scale, iters, tol)
        theta, res, b, it = state[0], state[1], state[2], state[3]
        res_r, b_r = self.goals(theta, res.goals, robust=True)
        if _improved(self, b, res, b_r, res_r) and it < iters:
            state = self._iterate(theta, res_r, b_r, lo, hi, g0, P, loss, scale,
                                  iters - it, tol)
            theta, res, b = state[0], state[1], state[2]
            it += state[3]
        r, Ju, Jr = self.linearise(b, res)
        return self._finish(theta, res, r, Ju, Jr, g0, P, loss, scale, var, state[4],
                            state[5], it)

    def _iterate(self, theta0: np.ndarray, res: InverseResult, b: Batch, lo: np.ndarray,
                 hi: np.ndarray, g0: np.ndarray | None, P: np.ndarray | None, loss: str,
                 scale: float | None, iters: int, tol: float
                 ) -> tuple[np.ndarray, InverseResult, Batch, int, bool, str]:
        """Levenberg-Marquardt on theta from ``theta0`` and its goals ``res``; returns
        ``(theta, goals, batch, iterations, converged, message)``."""
        theta = theta0.copy()
        goals = res.goals
        damping = DAMPING_INITIAL
        target_sq = float(np.sum(self.batch.y ** 2))
        message, converged, it = "iteration limit reached", False, 0

        def cost_of(r: np.ndarray, w: np.ndarray, th: np.ndarray) -> float:
            return _cost(r, w, th, g0, P)
        r, Ju, Jr = self.linearise(b, res)
        for it in range(1, iters + 1):
            w = _robust_weights(np.linalg.norm(r, axis=1), loss, scale) * self.stationary
            cost = cost_of(r, w, theta)
            if cost <= tol * tol * target_sq:
                message, converged = "the fit is exact to the tolerance", True
                it -= 1
                break
            A = np.einsum("n,nik,nil->kl", w, Jr, Jr)
            grad = np.einsum("n,nik,ni->k", w, Jr, np.nan_to_num(r, nan=0.0))
            if P is not None and g0 is not None:
                A = A + P.T @ P
                grad = grad + P.T @ (P @ (theta - g0))
            accepted = False
            short = False
            while damping <= DAMPING_MAX:
                step = _damped_step(A, grad, damping)
                trial = np.clip(theta + step, lo, hi)
                step = trial - theta
                short = bool(np.linalg.norm(step) <= tol * (1.0 + np.linalg.norm(theta)))
                if short and damping <= DAMPING_INITIAL:
                    # Even the (nearly) undamped step is negligible: nothing left to move.
                    message, converged = "the step is below the tolerance", True
                    break
                predicted = goals + np.einsum("nik,k->ni", self.sensitivity, step)
                res_t, b_t = self.goals(trial, predicted)
                res_t, r_t = self._keep_better(res_t, b_t, predicted)
                cost_t = cost_of(r_t, w, trial)
                if np.isfinite(cost_t) and cost_t < cost:
                    accepted = True
                    theta, res, b, goals = trial, res_t, b_t, res_t.goals
                    damping = max(damping * DAMPING_DECREASE, 1e-15)
                    break
                damping *= DAMPING_INCREASE
            if converged:
                it -= 1
                break
            if accepted and short:
                r, Ju, Jr = self.linearise(b, res)
                message, converged = "the step is below the tolerance", True
                break
            if not accepted:
                # Stationary when the Gauss-Newton step promises no relative gain (the
                # goals' own precision limits how small a decrease can be seen).
                gain = -float(grad @ _damped_step(A, grad, 0.0))
                converged = gain <= STATIONARY_GAIN * max(cost, 1e-300)
                message = ("no step lowered the cost; the gradient vanishes there"
                           if converged else "no step lowered the cost (damping at its "
                           "limit) although the gradient does not vanish")
                it -= 1
                break
            r, Ju, Jr = self.linearise(b, res)
            w_new = _robust_weights(np.linalg.norm(r, axis=1), loss, scale) * self.stationary
            if cost - cost_of(r, w_new, theta) <= COST_RTOL * cost and loss == "linear":
                message, converged = "the cost settled", True
                break
        return theta, res, b, max(it, 0), converged, message

    def _finish(self, theta: np.ndarray, res: InverseResult, r: np.ndarray, Ju: np.ndarray,
                Jr: np.ndarray, g0: np.ndarray | None, P: np.ndarray | None, loss: str,
                scale: float | None, var: float | None, converged: bool, message: str,
                iterations: int) -> CalibrationResult:
        th = self.theta
        w = _robust_weights(np.linalg.norm(r, axis=1), loss, scale) * self.stationary
        M = (np.sqrt(w)[:, None, None] * Jr).reshape(-1, th.size)
        rank, null, C, free = _identifiability(M, P)
        ny = r.shape[1]
        used = w > 0
        from .identifiability import jacobian_rank

        goal_rank = jacobian_rank(Ju[used]) if used.any() else np.zeros(0, dtype=int)
        dof = float(used.sum() * ny - np.sum(np.maximum(goal_rank, 0)) - rank)
        if var is not None:
            sigma2 = float(var)
        else:
            rss = float(np.sum(w * np.sum(np.nan_to_num(r, nan=0.0) ** 2, axis=1)))
            sigma2 = rss / dof if dof > 0 else float("nan")
        cov = sigma2 * C
        cov = np.where(free[:, None] | free[None, :], 0.0, cov)
        diag = np.arange(th.size)
        cov[diag, diag] = np.where(free, np.inf, cov[diag, diag])
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        unidentified = tuple(_name_direction(null[:, j], th.names) for j in range(null.shape[1]))
        if unidentified and P is None:
            warnings.warn(
                f"the data do not determine every calibrated parameter: the reduced Jacobian "
                f"has rank {rank} < {th.size}; unidentified direction(s): "
                f"{'; '.join(unidentified)} (they keep their initial values). Fix one "
                f"parameter of each (drop it from parameters=) or put a prior on theta.",
                IdentifiabilityWarning,
                stacklevel=3,
            )
        cost = _cost(r, w, theta, g0, P)
        inverse = CalibratedInverse(self.inverse, th.index, th.split(theta))
        return CalibrationResult(
            names=th.names, theta=theta, theta_std=std, covariance=cov, rank=rank,
            unidentified=unidentified, null_space=null, theta_range=None, goals=res,
            residuals=r, weights=w, noise_variance=sigma2, cost=cost, converged=converged,
            iterations=iterations, message=message, method="variable_projection",
            inverse=inverse,
        )


def _cost(r: np.ndarray, w: np.ndarray, theta: np.ndarray, g0: np.ndarray | None,
          P: np.ndarray | None) -> float:
    """``sum w |r|^2 + |P (theta - g0)|^2`` (rows with non-finite residuals count 0)."""
    data = float(np.sum(w * np.sum(np.nan_to_num(r, nan=0.0) ** 2, axis=1)))
    if P is None or g0 is None:
        return data
    d = P @ (theta - g0)
    return data + float(d @ d)


def _improved(problem: _Projection, b: Batch, res: InverseResult, b_r: Batch,
              res_r: InverseResult) -> bool:
    """Whether the user's inverse found goals of a lower fit than the fast one's."""
    r0 = problem.residual(b, res.goals)
    r1 = problem.residual(b_r, res_r.goals)
    c0 = float(np.sum(np.nan_to_num(r0, nan=np.inf) ** 2))
    c1 = float(np.sum(np.nan_to_num(r1, nan=np.inf) ** 2))
    return bool(np.isfinite(c1) and c1 < c0 * (1.0 - 1e-9))


def _damped_step(A: np.ndarray, grad: np.ndarray, damping: float) -> np.ndarray:
    """``-(A + damping diag(A))^+ grad``, pseudo-inverted so that directions ``A`` does not
    see take no step (they keep their value)."""
    d = np.diag(A).copy()
    M = A + damping * np.diag(np.where(d > 0, d, 0.0))
    vals, vecs = np.linalg.eigh(M)
    ok = vals > (THETA_RANK_RTOL ** 2) * max(float(vals.max(initial=0.0)), 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, vals, 1.0), 0.0)
    return -(vecs * inv) @ (vecs.T @ grad)
