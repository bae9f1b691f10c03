"""The goal-conditioned finite-horizon LQR of the paper's Reacher domain, batched over windows.

At the state ``x_0`` where a high-level step begins, the reacher's dynamics are linearised,
``A = df/dx``, ``B = df/da`` (symbolic Jacobians of :func:`~ohio_opt.models.reacher_dynamics`,
which match ``mujoco.mjd_transitionFD``), held for the window's ``T`` low-level steps, and the
gains ``K_0 … K_{T-1}`` of

    min  sum_{t<T} (x_t - z)^T Q (x_t - z) + a_t^T R a_t  +  (x_T - z)^T Q (x_T - z)

come from the backward Riccati recursion; the control is ``a_t = clip(K_t (x_t - z), -1, 1)``
with ``z`` the goal (joint angles and velocities).

The gains depend on the window's start state, so they are per-transition ``params`` of the
declarations here: the policy of step ``t`` has the ``(na, ns)`` matrix symbol ``K{t}``, and
the linearised dynamics have the symbols ``A`` ``(ns, ns)`` and ``B`` ``(ns, na)``. Every
numeric routine takes a batch of windows at once.

Choice made here: the linearisation is taken at zero control (``mjd_transitionFD`` in the
research code linearises at whatever ``ctrl`` the simulator holds). The reacher is affine in
the control, so ``B`` is the same either way and ``A`` differs only through the
configuration dependence of ``M(q)^{-1} tau``, which is small at the actuators' 0.05 gear.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from ohio_opt import Dynamics, ExplicitPolicy
from ohio_opt._validation import horizon as check_horizon
from ohio_opt._validation import is_real
from ohio_opt.errors import DeclarationError, InputError

from .reacher import reacher_dynamics

__all__ = [
    "REACHER_HORIZON",
    "REACHER_Q",
    "REACHER_R",
    "ReacherLQR",
    "batched_riccati_gains",
    "symbolic_riccati_gains",
    "lqr_policies",
    "lqr_window_policy",
    "clip_mask",
    "linear_dynamics",
    "gain_params",
]

#: Low-level steps per high-level step (0.1 s at the reacher's 0.02 s control step).
REACHER_HORIZON = 5
#: State cost on (q_shoulder, q_wrist, v_shoulder, v_wrist); the terminal cost is the same.
REACHER_Q = (10.0, 10.0, 1.0, 1.0)
#: Control cost on the two motors.
REACHER_R = (0.1, 0.1)
# Where the motors saturate (the MJCF's ctrlrange).
ACTION_LIMIT = 1.0


def _batch_matrix(x: Any, name: str, rows: int | None, cols: int | None) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or (rows is not None and arr.shape[1] != rows) or (
        cols is not None and arr.shape[2] != cols
    ):
        raise InputError(
            f"{name} must have shape (N, {rows or 'rows'}, {cols or 'cols'}), got {arr.shape}."
        )
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains non-finite values.")
    return arr


def _cost(x: Any, n: int, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    arr = np.diag(arr) if arr.ndim == 1 else arr
    if arr.shape != (n, n) or not np.all(np.isfinite(arr)):
        raise DeclarationError(f"{name} must be a finite ({n}, {n}) matrix or diagonal.")
    return arr


def batched_riccati_gains(
    A: Any, B: Any, Q: Any, R: Any, horizon: int, terminal: Any = None
) -> np.ndarray:
    """Finite-horizon LQR gains for a batch of linear systems.

    The batched counterpart of :func:`ohio_opt.models.riccati_gains`: the recursion runs
    over the ``horizon`` steps only, each step one batched solve over all systems.

    Parameters
    ----------
    A : (N, ns, ns) array
    B : (N, ns, na) array
    Q : (ns, ns) array or (ns,) diagonal
    R : (na, na) array or (na,) diagonal
    horizon : int
    terminal : (ns, ns) array or diagonal, optional
        Terminal cost, default ``Q``.

    Returns
    -------
    (N, horizon, na, ns) ndarray
        ``K[:, t]`` is the gain of step ``t`` in ``a_t = K_t (x_t - z)``.
    """
    A_ = _batch_matrix(A, "A", None, None)
    n, ns = A_.shape[0], A_.shape[1]
    if A_.shape[2] != ns:
        raise InputError(f"A must be square per system, got shape {A_.shape}.")
    B_ = _batch_matrix(B, "B", ns, None)
    if B_.shape[0] != n:
        raise InputError(f"A has {n} systems but B has {B_.shape[0]}.")
    na = B_.shape[2]
    Q_ = _cost(Q, ns, "Q")
    R_ = _cost(R, na, "R")
    P_T = Q_ if terminal is None else _cost(terminal, ns, "terminal")
    check_horizon(horizon, error=DeclarationError)
    P = np.broadcast_to(P_T, (n, ns, ns)).copy()
    Bt = np.swapaxes(B_, 1, 2)
    gains = np.empty((n, horizon, na, ns))
    for t in range(horizon - 1, -1, -1):
        BtP = Bt @ P
        S = R_ + BtP @ B_
        try:
            K = -np.linalg.solve(S, BtP @ A_)
        except np.linalg.LinAlgError as err:
            raise DeclarationError("R + B^T P B is singular; give R a positive diagonal.") from err
        P = Q_ + np.swapaxes(A_, 1, 2) @ P @ (A_ + B_ @ K)
        P = (P + np.swapaxes(P, 1, 2)) / 2
        gains[:, t] = K
    return gains


def symbolic_riccati_gains(
    A: Any, B: Any, Q: Any, R: Any, horizon: int, terminal: Any = None
) -> list[Any]:
    """The gains of :func:`batched_riccati_gains` as CasADi expressions of ``A``, ``B``,
    ``Q``, ``R``: differentiable in the cost weights (what calibrating them needs).

    Parameters
    ----------
    A : (ns, ns) casadi matrix
    B : (ns, na) casadi matrix
    Q : (ns,) diagonal or (ns, ns) casadi matrix
    R : (na,) diagonal or (na, na) casadi matrix
    horizon : int
    terminal : optional
        Terminal cost, default ``Q``.

    Returns
    -------
    list of ``horizon`` (na, ns) expressions
        ``K_t`` of ``a_t = K_t (x_t - z)``; scaling ``Q``, ``R`` (and ``terminal``) by one
        factor leaves them unchanged.
    """
    check_horizon(horizon, error=DeclarationError)

    def square(m: Any, n: int, name: str) -> Any:
        if m.shape == (n, n):
            return m
        if m.shape in ((n, 1), (1, n)):
            return ca.diag(m)
        raise DeclarationError(f"{name} must be a ({n},) diagonal or ({n}, {n}) matrix, got "
                               f"shape {m.shape}.")

    ns, na = A.shape[0], B.shape[1]
    if A.shape != (ns, ns) or B.shape[0] != ns:
        raise DeclarationError(f"A must be square and B have its rows, got {A.shape} and "
                               f"{B.shape}.")
    Q_ = square(Q, ns, "Q")
    R_ = square(R, na, "R")
    P = Q_ if terminal is None else square(terminal, ns, "terminal")
    gains: list[Any] = [None] * horizon
    for t in range(horizon - 1, -1, -1):
        BtP = ca.mtimes(B.T, P)
        K = -ca.solve(R_ + ca.mtimes(BtP, B), ca.mtimes(BtP, A))
        P = Q_ + ca.mtimes(ca.mtimes(A.T, P), A + ca.mtimes(B, K))
        P = (P + P.T) / 2
        gains[t] = K
    return gains


def lqr_window_policy(
    horizon: int = REACHER_HORIZON,
    *,
    n_state: int = 4,
    n_action: int = 2,
    action_limit: float = ACTION_LIMIT,
    log_costs: bool = False,
) -> ExplicitPolicy:
    """The LQR over a whole window, its gains symbolic in the cost weights ``Q`` and ``R``.

    The declaration that calibrating the costs needs: the window's observed states and
    actions at every step, not only its end state (from the start and end state alone the
    goal fits the end state exactly under any cost, so no cost is identifiable).

    - state: the window's states ``x_0 … x_{T-1}`` stacked, ``(T*ns,)``;
    - goal: ``z`` ``(ns,)``;
    - action: ``a_0 … a_{T-1}`` stacked, ``(T*na,)``, with ``a_t = K_t(A, B, Q, R)(x_t - z)``
      clipped to ``±action_limit`` where the param ``clip_mask`` is 1
      (:func:`clip_mask`: where the logged action sits at its limit; elsewhere the law is
      linear, which has the same exact solutions without the clip's flat regions);
    - params, in order: ``A`` ``(ns, ns)`` and ``B`` ``(ns, na)`` (the linearisation at
      ``x_0``, per window, as the controller computes its gains), ``clip_mask``
      ``(T*na,)``, and the cost diagonals ``Q`` ``(ns,)`` (also the terminal cost) and
      ``R`` ``(na,)``, which ``oo.calibrate(..., parameters=["Q", "R"])`` estimates.

    :meth:`ReacherLQR.window_params` gives the states and the per-window params from
    logged windows. The common scale of ``Q`` and ``R`` leaves the gains unchanged, so it
    is never identifiable.

    ``log_costs=True`` declares the natural logarithms of the weights instead, params
    ``log_Q`` and ``log_R``: every weight stays positive, a factor is a step of the same
    size whatever the weight, and the common scale is the fixed direction of equal
    log-weights.
    """
    check_horizon(horizon, error=DeclarationError)
    xs = ca.SX.sym("window_states", horizon * n_state)
    z = ca.SX.sym("z", n_state)
    A = ca.SX.sym("A", n_state, n_state)
    B = ca.SX.sym("B", n_state, n_action)
    mask = ca.SX.sym("clip_mask", horizon * n_action)
    if log_costs:
        Q_param, R_param = ca.SX.sym("log_Q", n_state), ca.SX.sym("log_R", n_action)
        Q, R = ca.exp(Q_param), ca.exp(R_param)
    else:
        Q_param = Q = ca.SX.sym("Q", n_state)
        R_param = R = ca.SX.sym("R", n_action)
    gains = symbolic_riccati_gains(A, B, Q, R, horizon)
    actions = []
    for t, K in enumerate(gains):
        u = ca.mtimes(K, xs[t * n_state:(t + 1) * n_state] - z)
        m = mask[t * n_action:(t + 1) * n_action]
        clipped = ca.fmin(ca.fmax(u, -action_limit), action_limit)
        actions.append(m * clipped + (1 - m) * u)
    return ExplicitPolicy(state=xs, goal=z, action=ca.vertcat(*actions),
                          params=[A, B, mask, Q_param, R_param])


def clip_mask(actions: Any, action_limit: float = ACTION_LIMIT) -> np.ndarray:
    """1.0 where a logged action sits at ``±action_limit`` (the clip was active), else 0."""
    a = np.asarray(actions, dtype=float)
    return (np.abs(a) >= action_limit * (1.0 - 1e-12)).astype(float)


def lqr_policies(
    horizon: int = REACHER_HORIZON,
    *,
    clip: bool = True,
    state: Any = None,
    goal: Any = None,
    n_state: int = 4,
    n_action: int = 2,
    action_limit: float = ACTION_LIMIT,
) -> list[ExplicitPolicy]:
    """One ``ExplicitPolicy`` per step, ``a_t = [clip](K_t (x - z))`` with params ``K{t}``.

    Parameters
    ----------
    horizon : int
        Number of steps (policies).
    clip : bool
        Clip the action to ``[-action_limit, action_limit]`` (the actuators saturate).
        The analytic inverse needs ``clip=False``: the clip makes the map nonlinear.
    state, goal : casadi symbols, optional
        Reuse existing symbols (for instance the dynamics' state).
    """
    check_horizon(horizon, error=DeclarationError)
    x = ca.SX.sym("x", n_state) if state is None else state
    z = ca.SX.sym("z", n_state) if goal is None else goal
    policies = []
    for t in range(horizon):
        K = ca.SX.sym(f"K{t}", n_action, n_state)
        a = ca.mtimes(K, x - z)
        if clip:
            a = ca.fmin(ca.fmax(a, -action_limit), action_limit)
        policies.append(ExplicitPolicy(state=x, goal=z, action=a, params=[K]))
    return policies


def linear_dynamics(n_state: int = 4, n_action: int = 2, *, offset: bool = True) -> Dynamics:
    """``x' = A x + B a + c`` with the per-transition params ``A``, ``B`` (and ``c``).

    With ``offset`` the first-order Taylor expansion at ``(x_0, 0)`` is exact there:
    ``c = f(x_0, 0) - A x_0`` carries the velocity-quadratic (Coriolis) terms that ``A x``
    alone misses. ``offset=False`` is the research code's form ``A x + B a``.
    """
    x = ca.SX.sym("x", n_state)
    a = ca.SX.sym("a", n_action)
    A = ca.SX.sym("A", n_state, n_state)
    B = ca.SX.sym("B", n_state, n_action)
    nxt = ca.mtimes(A, x) + ca.mtimes(B, a)
    params = [A, B]
    if offset:
        c = ca.SX.sym("c", n_state)
        nxt = nxt + c
        params.append(c)
    return Dynamics(state=x, action=a, next_state=nxt, params=params)


def gain_params(gains: np.ndarray) -> dict[str, np.ndarray]:
    """``{"K0": (N, na, ns), …}`` from ``(N, T, na, ns)`` gains, as ``solve(params=)`` takes."""
    g = np.asarray(gains, dtype=float)
    if g.ndim != 4:
        raise InputError(f"gains must have shape (N, T, na, ns), got {g.shape}.")
    return {f"K{t}": g[:, t] for t in range(g.shape[1])}


@lru_cache(maxsize=1)
def _nonlinear_dynamics() -> Dynamics:
    # Building the rigid-body expression takes a fraction of a second: do it once.
    return reacher_dynamics()


@lru_cache(maxsize=1)
def _linearisation() -> ca.Function:
    d = _nonlinear_dynamics()
    zero = ca.DM.zeros(d.n_action)
    A = ca.substitute(ca.jacobian(d.next_state, d.state), d.action, zero)
    B = ca.substitute(ca.jacobian(d.next_state, d.action), d.action, zero)
    c = ca.substitute(d.next_state, d.action, zero) - ca.mtimes(A, d.state)
    return ca.Function("linearise", [d.state], [A, B, c])


@dataclass(frozen=True)
class ReacherLQR:
    """The reacher's goal-conditioned LQR with its costs; numeric parts batched over windows.

    Parameters
    ----------
    Q, R : sequences
        Diagonals of the state and control costs (the terminal cost is ``Q``).
    horizon : int
        Steps per window.
    """

    Q: tuple[float, ...] = REACHER_Q
    R: tuple[float, ...] = REACHER_R
    horizon: int = REACHER_HORIZON

    def __post_init__(self) -> None:
        # Refused here rather than as a singular or indefinite Riccati step inside gains().
        for name, value, size, low in (("Q", self.Q, len(REACHER_Q), "non-negative"),
                                       ("R", self.R, len(REACHER_R), "positive")):
            arr = np.asarray(value, dtype=float) if np.ndim(value) == 1 else None
            if arr is None or arr.size != size or not np.all(np.isfinite(arr)) or not (
                np.all(arr > 0) if low == "positive" else np.all(arr >= 0)
            ):
                raise InputError(f"{name} must be {size} finite {low} weights (the diagonal "
                                 f"of the cost), got {value!r}.")
            object.__setattr__(self, name, tuple(float(v) for v in arr))
        object.__setattr__(self, "horizon", check_horizon(self.horizon, "ReacherLQR"))

    def scaled(self, *, control: float = 1.0, state: float = 1.0) -> ReacherLQR:
        """The same controller with ``R`` times ``control`` and ``Q`` times ``state``."""
        for name, factor in (("control", control), ("state", state)):
            if not (is_real(factor) and np.isfinite(factor) and factor > 0):
                raise InputError(f"{name} must be a positive finite factor, got {factor!r}.")
        return ReacherLQR(
            Q=tuple(state * q for q in self.Q), R=tuple(control * r for r in self.R),
            horizon=self.horizon,
        )

    @property
    def dynamics(self) -> Dynamics:
        """The nonlinear one-step dynamics the controller is linearised from (shared)."""
        return _nonlinear_dynamics()

    def linearise(self, states: Any) -> tuple[np.ndarray, np.ndarray]:
        """``A (N, 4, 4)``, ``B (N, 4, 2)`` at zero control for ``(N, 4)`` states."""
        A, B, _ = self.linearise_affine(states)
        return A, B

    def linearise_affine(self, states: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``A``, ``B`` and the offset ``c (N, 4)`` with ``f(x_0, a) = A x_0 + B a + c``."""
        x = np.asarray(states, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.dynamics.n_state:
            raise InputError(f"states must have shape (N, {self.dynamics.n_state}), got {x.shape}.")
        n = x.shape[0]
        ns, na = self.dynamics.n_state, self.dynamics.n_action
        if n == 0:
            return np.zeros((0, ns, ns)), np.zeros((0, ns, na)), np.zeros((0, ns))
        A, B, c = _linearisation().map(n)(x.T)
        # CasADi's map concatenates the matrices horizontally: (rows, N*cols).
        A_ = np.asarray(A.full()).reshape(ns, n, ns).transpose(1, 0, 2)
        B_ = np.asarray(B.full()).reshape(ns, n, na).transpose(1, 0, 2)
        return A_, B_, np.asarray(c.full()).T

    def gains(self, A: Any, B: Any) -> np.ndarray:
        """``(N, T, na, ns)`` Riccati gains for linear models ``A``, ``B``."""
        return batched_riccati_gains(A, B, np.diag(self.Q), np.diag(self.R), self.horizon)

    def gains_at(self, states: Any) -> np.ndarray:
        """Gains of windows starting at ``(N, 4)`` states, from the true linearisation."""
        return self.gains(*self.linearise(states))

    def window_params(self, states: Any, actions: Any
                      ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Logged windows as :func:`lqr_window_policy` reads them.

        Parameters
        ----------
        states : (N, T, 4)
            The controller states at every step of each window (``T = horizon``).
        actions : (N, T, 2)
            The logged actions.

        Returns
        -------
        (window states (N, T*4), params {"A", "B", "clip_mask"})
            ``A``, ``B`` the linearisation at each window's first state; the costs ``Q``,
            ``R`` are not included (they are calibrated, or see :meth:`cost_params`).
        """
        x = np.asarray(states, dtype=float)
        a = np.asarray(actions, dtype=float)
        ns, na = self.dynamics.n_state, self.dynamics.n_action
        if x.ndim != 3 or x.shape[1:] != (self.horizon, ns):
            raise InputError(f"states must have shape (N, {self.horizon}, {ns}), got "
                             f"{x.shape}.")
        if a.shape != (x.shape[0], self.horizon, na):
            raise InputError(f"actions must have shape ({x.shape[0]}, {self.horizon}, {na}), "
                             f"got {a.shape}.")
        A, B = self.linearise(x[:, 0])
        n = x.shape[0]
        return x.reshape(n, -1), {"A": A, "B": B,
                                  "clip_mask": clip_mask(a.reshape(n, -1))}

    def cost_params(self, n: int) -> dict[str, np.ndarray]:
        """``{"Q": (n, 4), "R": (n, 2)}``: this controller's costs for ``n`` windows."""
        return {"Q": np.tile(np.asarray(self.Q, dtype=float), (n, 1)),
                "R": np.tile(np.asarray(self.R, dtype=float), (n, 1))}

    @staticmethod
    def act(states: Any, goals: Any, gains_t: Any) -> np.ndarray:
        """``clip(K_t (x - z), -1, 1)`` for a batch: ``(N, 4), (N, 4), (N, 2, 4) -> (N, 2)``."""
        e = np.asarray(states, dtype=float) - np.asarray(goals, dtype=float)
        a = np.einsum("nij,nj->ni", np.asarray(gains_t, dtype=float), e)
        return np.clip(a, -ACTION_LIMIT, ACTION_LIMIT)
