"""The contract every inverse method shares.

In the spirit of cvxpy's reductions, a method says whether it ``applies_to`` a forward
map (and if not, why), is built once from the map and its settings, and then ``solve``s
validated batches (``Batch``) into an ``InverseResult``. ``derive_inverse`` picks a
method and wraps it in ``Inverse``. The settings of every method derive from
``MethodSettings``; ``goal_box``, ``initial_goals`` and ``tolerance_of`` are the
per-solve inputs every method reads the same way.
"""

from __future__ import annotations

import dataclasses
import difflib
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .._validation import as_real_array
from ..errors import InputError
from .result import InverseResult

__all__ = ["Batch", "InverseMethod", "MethodSettings", "check_option_names", "goal_box",
           "initial_goals", "tolerance_of"]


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
