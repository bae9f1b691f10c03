"""A unicycle tracking a target position: a saturated controller whose goal the data do not
always determine.

State ``(x, y, heading)``, goal the target position ``(gx, gy)``, action ``(v, omega)``.
The controller drives at ``v = vmax tanh(k_v |g - p|)`` and turns at
``omega = clip(k_w * heading error, -wmax, wmax)`` (CasADi ``fmin``/``fmax``); the dynamics
are Euler steps of ``dt``. Far from the robot the speed saturates and off its heading the
turn rate does: there the goal's Jacobian nearly vanishes, the case where an inverse
started at the wrong goal stalls (the inverse's multi-start and its identifiability
warnings are tested and benchmarked on it).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ohio_opt import Dynamics, ExplicitPolicy
from ohio_opt._validation import is_real, positive_int
from ohio_opt.errors import InputError


def unicycle_tracker(dt: float = 0.1, vmax: float = 1.0, k_v: float = 1.0, k_w: float = 2.0,
                     wmax: float = 1.5) -> tuple[ExplicitPolicy, Dynamics]:
    """The saturated tracking controller and the unicycle's Euler dynamics (module docstring)."""
    for name, value in (("dt", dt), ("vmax", vmax), ("k_v", k_v), ("k_w", k_w),
                        ("wmax", wmax)):
        if not (is_real(value) and np.isfinite(value) and value > 0):
            raise InputError(f"{name} must be a positive number, got {value!r}.")
    s, g, a = ca.SX.sym("s", 3), ca.SX.sym("g", 2), ca.SX.sym("a", 2)
    dx, dy = g[0] - s[0], g[1] - s[1]
    dist = ca.sqrt(dx * dx + dy * dy)
    heading = ca.atan2(dy, dx) - s[2]
    err = ca.atan2(ca.sin(heading), ca.cos(heading))
    act = ca.vertcat(vmax * ca.tanh(k_v * dist), ca.fmin(ca.fmax(k_w * err, -wmax), wmax))
    policy = ExplicitPolicy(state=s, goal=g, action=act)
    nxt = s + dt * ca.vertcat(a[0] * ca.cos(s[2]), a[0] * ca.sin(s[2]), a[1])
    return policy, Dynamics(state=s, action=a, next_state=nxt)


def identifiable_windows(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` start poses anywhere in a 10 x 10 field and goals 0.2-2.5 ahead within 0.7 rad
    of the heading, where the turn rate is not saturated at the true goal (the data
    determine it): ``(states (n, 3), goals (n, 2))``."""
    positive_int(n, "n")
    rng = np.random.default_rng(seed)
    S = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n),
                         rng.uniform(-np.pi, np.pi, n)])
    d = rng.uniform(0.2, 2.5, n)
    phi = S[:, 2] + rng.uniform(-0.7, 0.7, n)
    return S, S[:, :2] + d[:, None] * np.column_stack([np.cos(phi), np.sin(phi)])
