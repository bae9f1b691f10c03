"""A unicycle tracking a target position: the saturated controller of the inverse tests.

State ``(x, y, heading)``, goal the target position ``(gx, gy)``; the controller drives at
``v = vmax tanh(k_v |g - p|)`` and turns at ``omega = clip(k_w * heading error, -wmax,
wmax)`` (``fmin``/``fmax``), Euler steps of ``DT``. Far from the robot the speed saturates
and off its heading the turn rate does: there the goal's Jacobian nearly vanishes.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

import ohio_opt as oo

DT, VMAX, K_V, K_W, WMAX = 0.1, 1.0, 1.0, 2.0, 1.5
HORIZON = 3


def unicycle() -> tuple[oo.ExplicitPolicy, oo.Dynamics]:
    s, g, a = ca.SX.sym("s", 3), ca.SX.sym("g", 2), ca.SX.sym("a", 2)
    dx, dy = g[0] - s[0], g[1] - s[1]
    dist = ca.sqrt(dx * dx + dy * dy)
    heading = ca.atan2(dy, dx) - s[2]
    err = ca.atan2(ca.sin(heading), ca.cos(heading))
    act = ca.vertcat(VMAX * ca.tanh(K_V * dist), ca.fmin(ca.fmax(K_W * err, -WMAX), WMAX))
    pol = oo.ExplicitPolicy(state=s, goal=g, action=act)
    nxt = s + DT * ca.vertcat(a[0] * ca.cos(s[2]), a[0] * ca.sin(s[2]), a[1])
    return pol, oo.Dynamics(state=s, action=a, next_state=nxt)


def windows(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Start poses anywhere in a 10 x 10 field and goals 0.2-2.5 ahead within 0.7 rad of
    the heading (the turn rate is not saturated there: the true goal is identifiable)."""
    rng = np.random.default_rng(seed)
    S = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n),
                         rng.uniform(-np.pi, np.pi, n)])
    d = rng.uniform(0.2, 2.5, n)
    phi = S[:, 2] + rng.uniform(-0.7, 0.7, n)
    return S, S[:, :2] + d[:, None] * np.column_stack([np.cos(phi), np.sin(phi)])
