"""Goal-conditioned linear-quadratic regulators.

The controller of the paper's linear and Reacher domains tracks a goal ``u`` (a desired
state) with ``a_t = K_t (s_t - u)``. ``K_t`` come from the backward Riccati recursion of
the finite-horizon problem

    min  sum_{t<T} (s_t - u)^T Q (s_t - u) + a_t^T R a_t  +  (s_T - u)^T Q_T (s_T - u)

for ``s_{t+1} = A s_t + B a_t``, or from the discrete algebraic Riccati equation for the
stationary gain. Gains are numeric; ``goal_conditioned_lqr`` wraps them into
``ExplicitPolicy`` declarations ready for ``derive_inverse``.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from ohio_opt.declarations import ExplicitPolicy
from ohio_opt.errors import DeclarationError

__all__ = ["riccati_gains", "stationary_gain", "goal_conditioned_lqr"]


def _matrices(A: Any, B: Any, Q: Any, R: Any) -> tuple[np.ndarray, ...]:
    A_ = np.atleast_2d(np.asarray(A, dtype=float))
    B_ = np.asarray(B, dtype=float)
    if B_.ndim == 1:
        B_ = B_[:, None]
    n, m = A_.shape[0], B_.shape[1]
    Q_ = np.asarray(Q, dtype=float)
    Q_ = np.diag(Q_) if Q_.ndim == 1 else Q_
    R_ = np.atleast_2d(np.asarray(R, dtype=float))
    R_ = np.diag(R_[0]) if R_.shape == (1, m) and m > 1 else R_
    if A_.shape != (n, n):
        raise DeclarationError(f"A must be square, got shape {A_.shape}.")
    if B_.shape[0] != n:
        raise DeclarationError(f"B must have {n} rows like A, got shape {B_.shape}.")
    if Q_.shape != (n, n):
        raise DeclarationError(f"Q must be ({n}, {n}) or a length-{n} diagonal, got {Q_.shape}.")
    if R_.shape != (m, m):
        raise DeclarationError(f"R must be ({m}, {m}) or a length-{m} diagonal, got {R_.shape}.")
    for name, M in (("A", A_), ("B", B_), ("Q", Q_), ("R", R_)):
        if not np.all(np.isfinite(M)):
            raise DeclarationError(f"{name} must be finite.")
    if np.min(np.linalg.eigvalsh((Q_ + Q_.T) / 2)) < -1e-12:
        raise DeclarationError("Q must be positive semi-definite.")
    if np.min(np.linalg.eigvalsh((R_ + R_.T) / 2)) < -1e-12:
        raise DeclarationError("R must be positive semi-definite.")
    return A_, B_, Q_, R_


def riccati_gains(
    A: Any, B: Any, Q: Any, R: Any, horizon: int, terminal: Any = None
) -> list[np.ndarray]:
    """Finite-horizon LQR gains ``K_0, ..., K_{T-1}`` with ``a_t = K_t (s_t - u)``.

    Parameters
    ----------
    A, B : arrays
        Dynamics ``s' = A s + B a``.
    Q, R : arrays
        State and action cost (matrices or diagonals); ``R`` may be singular as long as
        ``R + B^T P B`` is invertible at every step.
    horizon : int
        Number of gains ``T``.
    terminal : array, optional
        Terminal cost ``Q_T``; default ``Q``.
    """
    A_, B_, Q_, R_ = _matrices(A, B, Q, R)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise DeclarationError(f"horizon must be a positive integer, got {horizon!r}.")
    P = Q_ if terminal is None else np.asarray(terminal, dtype=float)
    if P.ndim == 1:
        P = np.diag(P)
    if P.shape != Q_.shape:
        raise DeclarationError(f"terminal must have Q's shape {Q_.shape}, got {P.shape}.")
    gains: list[np.ndarray] = []
    for _ in range(horizon):
        S = R_ + B_.T @ P @ B_
        try:
            K = -np.linalg.solve(S, B_.T @ P @ A_)
        except np.linalg.LinAlgError as err:
            raise DeclarationError(
                "R + B^T P B is singular; give R a positive diagonal."
            ) from err
        P = Q_ + A_.T @ P @ (A_ + B_ @ K)
        P = (P + P.T) / 2
        gains.append(K)
    return gains[::-1]


def stationary_gain(A: Any, B: Any, Q: Any, R: Any) -> np.ndarray:
    """Infinite-horizon LQR gain from the discrete algebraic Riccati equation."""
    A_, B_, Q_, R_ = _matrices(A, B, Q, R)
    # scipy's DARE needs a non-singular R; the limit of the recursion is the same for
    # R -> 0 whenever B^T P B is positive definite.
    R_eff = R_ if np.min(np.linalg.eigvalsh(R_)) > 1e-12 else R_ + 1e-10 * np.eye(R_.shape[0])
    P = scipy.linalg.solve_discrete_are(A_, B_, Q_, R_eff)
    return -np.linalg.solve(R_ + B_.T @ P @ B_, B_.T @ P @ A_)


def goal_conditioned_lqr(
    gains: list[np.ndarray] | np.ndarray,
    *,
    state: Any = None,
    goal: Any = None,
    action_low: Any = None,
    action_high: Any = None,
) -> list[ExplicitPolicy]:
    """``ExplicitPolicy`` declarations ``a_t = K_t (s - u)``, one per gain.

    Parameters
    ----------
    gains : list of (na, ns) arrays, or one array
        From ``riccati_gains`` or ``stationary_gain``.
    state, goal : casadi symbols, optional
        Reuse existing symbols (for instance the dynamics' state); created otherwise.
    action_low, action_high : arrays, optional
        Clip the action to this box (``fmin``/``fmax``), as actuators saturate.
    """
    Ks = [np.atleast_2d(np.asarray(K, dtype=float)) for K in (
        gains if isinstance(gains, list | tuple) else [gains])]
    na, ns = Ks[0].shape
    s = ca.SX.sym("s", ns) if state is None else state
    u = ca.SX.sym("u", ns) if goal is None else goal
    policies = []
    for K in Ks:
        if K.shape != (na, ns):
            raise DeclarationError(f"all gains must have shape {(na, ns)}, got {K.shape}.")
        a = ca.mtimes(ca.DM(K), s - u)
        if action_low is not None:
            a = ca.fmax(a, ca.DM(np.broadcast_to(np.asarray(action_low, float), (na,))))
        if action_high is not None:
            a = ca.fmin(a, ca.DM(np.broadcast_to(np.asarray(action_high, float), (na,))))
        policies.append(ExplicitPolicy(state=s, goal=u, action=a))
    return policies
