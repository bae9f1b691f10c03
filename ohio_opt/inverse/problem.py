"""The forward map an inverse method inverts, composed from the declarations.

Both of the paper's cases reduce to one map ``y = g(z, u, p)``:

- state-only case (Algorithm 2, with dynamics): ``z = s_0`` and ``y = s_T``, the state after
  ``horizon`` closed-loop low-level steps under goal ``u``;
- observed-action case (Algorithm 3, no dynamics): ``z = (s_0, ..., s_{T-1})``, the observed
  states of the window, and ``y = (a_0, ..., a_{T-1})``, the actions the controller would
  take at them under goal ``u`` (teacher forcing).

Known per-transition quantities ``p`` are held constant over the window.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np

from .._batch import BatchedFunction, ParamLayout
from ..declarations import Dynamics, ExplicitPolicy, ImplicitPolicy
from ..errors import DeclarationError, InverseError

__all__ = ["ForwardMap", "ImplicitMap", "compose", "compose_implicit"]


@dataclass(frozen=True, eq=False)
class MapSizes:
    """What every forward map states: its case, horizon, widths and parameter layout
    (see :class:`ForwardMap` for each field)."""

    case: str
    horizon: int
    n_state: int
    n_goal: int
    n_action: int
    n_input: int
    n_target: int
    layout: ParamLayout


@dataclass(frozen=True, eq=False)
class ForwardMap(MapSizes):
    """``y = g(z, u, p)`` with its sizes and batched evaluators (a CasADi graph).

    Attributes
    ----------
    case : {"state", "action"}
        Which of the paper's cases the map describes.
    horizon : int
        Low-level steps per high-level step.
    n_state, n_goal : int
        Widths of one state and of the goal.
    n_input, n_target : int
        Widths of ``z`` and ``y`` (``horizon * n_state`` and ``horizon * n_action`` in the
        observed-action case).
    layout : ParamLayout
        The per-transition parameters in the order ``solve(params=...)`` takes them.
    """

    z: Any
    u: Any
    p: tuple[Any, ...]
    y: Any
    implicit: bool = False
    """True when the controller is an optimisation problem solved inside the map."""

    @property
    def _threads(self) -> int | None:
        # Solver plugins keep per-call state: evaluate maps holding them serially.
        return 1 if self.implicit else None

    @cached_property
    def function(self) -> ca.Function:
        return ca.Function("g", [self.z, self.u, *self.p], [self.y])

    @cached_property
    def is_affine(self) -> bool:
        if self.implicit:
            return False
        return bool(ca.is_linear(self.y, self.u))

    @cached_property
    def jacobian(self) -> Any:
        return ca.jacobian(self.y, self.u)

    @cached_property
    def value_and_jacobian(self) -> BatchedFunction:
        """``(z, u, p) -> (y, dy/du)`` batched."""
        return BatchedFunction(
            ca.Function("g_jac", [self.z, self.u, *self.p], [self.y, self.jacobian]),
            self._threads,
        )

    @cached_property
    def value(self) -> BatchedFunction:
        return BatchedFunction(self.function, self._threads)

    @cached_property
    def affine_parts(self) -> BatchedFunction:
        """``(z, p) -> (M, c)`` with ``y = M u + c``; only meaningful when affine."""
        M = self.jacobian
        c = ca.substitute(self.y, self.u, ca.DM.zeros(self.n_goal))
        return BatchedFunction(ca.Function("g_affine", [self.z, *self.p], [M, c]))

    @cached_property
    def constant_affine(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """``(M, Phi, c0)`` with ``y = M u + Phi z + c0`` when none depends on z or p."""
        M = self.jacobian
        c = ca.substitute(self.y, self.u, ca.DM.zeros(self.n_goal))
        inputs = ca.vertcat(self.z, *[ca.vec(q) for q in self.p])
        if ca.depends_on(M, inputs):
            return None
        if not ca.is_linear(c, self.z):
            return None
        Phi = ca.jacobian(c, self.z)
        if self.p and ca.depends_on(Phi, inputs):
            return None
        if self.p and ca.depends_on(c, ca.vertcat(*[ca.vec(q) for q in self.p])):
            return None
        c0 = ca.substitute(c, self.z, ca.DM.zeros(self.n_input))
        f = ca.Function("const", [], [M, Phi, c0])
        M_, Phi_, c0_ = (np.asarray(v.full()) for v in f.call([]))
        return M_, Phi_, c0_.reshape(-1)


def _as_policy_list(policy: Any, horizon: int) -> list[Any]:
    if isinstance(policy, ExplicitPolicy | ImplicitPolicy):
        return [policy] * horizon
    if isinstance(policy, Sequence) and not isinstance(policy, str):
        pols = list(policy)
        same_kind = all(isinstance(p, ExplicitPolicy) for p in pols) or all(
            isinstance(p, ImplicitPolicy) for p in pols
        )
        if not pols or not same_kind:
            raise DeclarationError(
                "policy must be a policy or a non-empty sequence of policies of one kind (all "
                f"ExplicitPolicy or all ImplicitPolicy), got {[type(p).__name__ for p in pols]}."
            )
        if len(pols) != horizon:
            raise InverseError(
                f"{len(pols)} policies were given for horizon={horizon}; pass one policy per "
                f"low-level step (or a single time-invariant policy)."
            )
        return pols
    raise DeclarationError(
        f"policy must be an ExplicitPolicy, an ImplicitPolicy or a sequence of ExplicitPolicy, "
        f"got {type(policy).__name__}."
    )


def _as_dynamics_list(dynamics: Any, horizon: int) -> list[Dynamics] | None:
    """One ``Dynamics`` per low-level step (a single one is time-invariant), or None."""
    if dynamics is None:
        return None
    if isinstance(dynamics, Dynamics):
        return [dynamics] * horizon
    if isinstance(dynamics, Sequence) and not isinstance(dynamics, str):
        dyns = list(dynamics)
        if not dyns or not all(isinstance(d, Dynamics) for d in dyns):
            raise InverseError(
                "dynamics must be an ohio_opt.Dynamics, a sequence of them (one per step) or "
                f"None, got {[type(d).__name__ for d in dyns]}."
            )
        if len(dyns) != horizon:
            raise InverseError(
                f"{len(dyns)} dynamics were given for horizon={horizon}; pass one per "
                f"low-level step (or a single time-invariant one)."
            )
        return dyns
    raise InverseError(
        f"dynamics must be an ohio_opt.Dynamics or None, got {type(dynamics).__name__}."
    )


def _check_compatible(pols: Sequence[ExplicitPolicy], dynamics: Dynamics | None) -> None:
    ref = pols[0]
    for t, p in enumerate(pols[1:], start=1):
        if (p.n_state, p.n_goal, p.n_action) != (ref.n_state, ref.n_goal, ref.n_action):
            raise DeclarationError(
                f"policy {t} has (state, goal, action) widths {(p.n_state, p.n_goal, p.n_action)}"
                f" but policy 0 has {(ref.n_state, ref.n_goal, ref.n_action)}; every step's "
                f"controller must share them."
            )
    if dynamics is not None:
        if dynamics.n_state != ref.n_state:
            raise DeclarationError(
                f"the policy's state has {ref.n_state} elements but the dynamics' state has "
                f"{dynamics.n_state}; they must describe the same state."
            )
        if dynamics.n_action != ref.n_action:
            raise DeclarationError(
                f"the policy's action has {ref.n_action} elements but the dynamics take "
                f"{dynamics.n_action}; the mismatched action widths must agree."
            )


def _index_of(sym: Any, symbols: Sequence[Any]) -> int:
    for i, q in enumerate(symbols):
        if type(q) is type(sym) and q.shape == sym.shape and ca.is_equal(q, sym):
            return i
    raise InverseError(f"internal: param {sym} not in the layout")  # pragma: no cover


def _layout(pols: Sequence[Any], dyns: Sequence[Dynamics] | None) -> ParamLayout:
    """The per-transition params of the window: the policies' then the dynamics'."""
    groups = [list(p.params) for p in pols]
    for d in dyns or []:
        groups.append(list(d.params))
    return ParamLayout.from_groups(groups)


def compose(
    policy: Any,
    dynamics: Dynamics | Sequence[Dynamics] | None,
    horizon: int,
    policy_function: Any = None,
) -> ForwardMap:
    """Compose the forward map of a policy (sequence) and optional dynamics.

    ``policy_function(p)`` turns one policy into a ``casadi.Function`` ``(s, u, *params) ->
    a``; by default the explicit policy's own. Implicit policies pass a solver-backed one.
    """
    pols = _as_policy_list(policy, horizon)
    dyns = _as_dynamics_list(dynamics, horizon)
    for d in dyns if dyns is not None else [None]:
        _check_compatible(pols, d)
    implicit = policy_function is not None
    layout = _layout(pols, dyns)
    ns, nu, na = pols[0].n_state, pols[0].n_goal, pols[0].n_action
    make = policy_function or (lambda pol: pol.function())
    built: dict[int, Any] = {}
    for p in pols + list(dyns or []):
        if id(p) not in built:
            built[id(p)] = p.function() if isinstance(p, Dynamics) else make(p)
    pol_fs = [built[id(p)] for p in pols]
    dyn_fs = [built[id(d)] for d in dyns] if dyns is not None else None

    def build(kind: Any) -> ForwardMap:
        u = kind.sym("u", nu)
        p = tuple(
            kind.sym(name, *shape)
            for name, shape in zip(layout.names, layout.shapes, strict=True)
        )

        def args_for(own: Sequence[Any]) -> list[Any]:
            return [p[_index_of(q, layout.symbols)] for q in own]

        if dyns is not None and dyn_fs is not None:
            z = kind.sym("s0", ns)
            x = z
            for f, pol, g, dyn in zip(pol_fs, pols, dyn_fs, dyns, strict=True):
                a = f(x, u, *args_for(pol.params))
                x = g(x, a, *args_for(dyn.params))
            y = x
            case, n_input, n_target = "state", ns, ns
        else:
            z = kind.sym("s", ns * horizon)
            acts = [
                f(z[t * ns : (t + 1) * ns], u, *args_for(pol.params))
                for t, (f, pol) in enumerate(zip(pol_fs, pols, strict=True))
            ]
            y = ca.vertcat(*acts)
            case, n_input, n_target = "action", ns * horizon, na * horizon
        return ForwardMap(
            case=case,
            horizon=horizon,
            n_state=ns,
            n_goal=nu,
            n_action=na,
            n_input=n_input,
            n_target=n_target,
            layout=layout,
            z=z,
            u=u,
            p=p,
            y=y,
            implicit=implicit,
        )

    if implicit:
        return build(ca.MX)
    try:
        return build(ca.SX)
    except RuntimeError:
        # Some MX operations (solver calls, interpolants) cannot be expanded to SX.
        return build(ca.MX)


@dataclass(frozen=True, eq=False)
class ImplicitMap(MapSizes):
    """The forward map of implicit controllers (``ImplicitPolicy``): goal -> action, or
    goal -> state after the horizon through the dynamics, where each action solves the
    controller's optimisation problem.

    It carries the sizes, the param layout and the declarations, but no CasADi graph:
    the inverse LP works on the LPs' matrices and solves them through
    ``ohio_opt.solvers``, so building a differentiable solver is left to the methods that
    need one (``casadi``, built on first use, for ``kkt``).

    Attributes
    ----------
    case, horizon, n_state, n_goal, n_action, n_input, n_target, layout
        As for ``ForwardMap``.
    policies : tuple of ImplicitPolicy
        One per low-level step.
    dynamics : tuple of Dynamics or None
        One per low-level step (the state case), or None (the observed-action case).
    problem_class : {"lp", "qp", "nlp"}
        The widest class among the policies.
    """

    policies: tuple[ImplicitPolicy, ...]
    dynamics: tuple[Dynamics, ...] | None
    problem_class: str
    implicit: bool = True
    is_affine: bool = False

    @cached_property
    def casadi(self) -> ForwardMap:
        """The same map with each problem solved by a CasADi solver (differentiable)."""
        from ..declarations.forward import solver_function

        return compose(list(self.policies), None if self.dynamics is None
                       else list(self.dynamics), self.horizon, policy_function=solver_function)


def compose_implicit(
    policy: Any, dynamics: Dynamics | Sequence[Dynamics] | None, horizon: int
) -> ImplicitMap:
    """The ``ImplicitMap`` of an implicit policy (sequence) and optional dynamics."""
    pols = _as_policy_list(policy, horizon)
    dyns = _as_dynamics_list(dynamics, horizon)
    for d in dyns if dyns is not None else [None]:
        _check_compatible(pols, d)
    classes = {p.problem_class for p in pols}
    cls = "nlp" if "nlp" in classes else ("qp" if "qp" in classes else "lp")
    ns, nu, na = pols[0].n_state, pols[0].n_goal, pols[0].n_action
    state = dyns is not None
    return ImplicitMap(
        case="state" if state else "action",
        horizon=horizon,
        n_state=ns,
        n_goal=nu,
        n_action=na,
        n_input=ns if state else ns * horizon,
        n_target=ns if state else na * horizon,
        layout=_layout(pols, dyns),
        policies=tuple(pols),
        dynamics=None if dyns is None else tuple(dyns),
        problem_class=cls,
    )
