"""What reacher's learned policies see of an observation (the BC, IQL and SAC networks)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["policy_features", "raw_observations"]


def policy_features(observations: Any) -> np.ndarray:
    """What the learned policies see: ``(cos q, sin q, to_target, velocity)``, ``(K, 8)``.

    The shoulder angle is unbounded (it winds up over an episode) while the task is
    periodic in it; raw angles make BC extrapolate and spin the arm.
    """
    obs = np.asarray(observations, dtype=float)
    q = obs[..., 0:2]
    return np.concatenate([np.cos(q), np.sin(q), obs[..., 2:4], obs[..., 4:6]], axis=-1)


def raw_observations(observations: Any) -> np.ndarray:
    """The observation as it is, ``(K, 6)`` (unbounded shoulder angle included): what the
    research code's policies see."""
    return np.asarray(observations, dtype=float)
