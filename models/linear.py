"""Linear time-invariant systems."""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg

from ohio_opt.declarations import Dynamics
from ohio_opt.errors import DeclarationError

__all__ = ["zero_order_hold", "double_integrator"]


def zero_order_hold(Ac: Any, Bc: Any, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``ds/dt = Ac s + Bc a`` with the action held over ``dt``."""
    Ac_ = np.atleast_2d(np.asarray(Ac, dtype=float))
    Bc_ = np.asarray(Bc, dtype=float)
    if Bc_.ndim == 1:
        Bc_ = Bc_[:, None]
    n, m = Ac_.shape[0], Bc_.shape[1]
    if Ac_.shape != (n, n) or Bc_.shape[0] != n:
        raise DeclarationError(
            f"Ac must be square and Bc have {n} rows, got {Ac_.shape}, {Bc_.shape}."
        )
    if not (np.isfinite(dt) and dt > 0):
        raise DeclarationError(f"dt must be positive, got {dt!r}.")
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = Ac_, Bc_
    E = scipy.linalg.expm(big * dt)
    return E[:n, :n], E[:n, n:]


def double_integrator(dt: float) -> Dynamics:
    """Position-velocity double integrator ``A = [[1, dt], [0, 1]]``, ``B = [[dt^2/2], [dt]]``."""
    A, B = zero_order_hold([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], dt)
    return Dynamics.linear(A, B)
