"""Measurements behind the Observed-State column: what its goal is and what the LQR makes of it.

The Observed-State baseline's goal for a window is the state observed at its end,
``z = x_5`` (joint angles and velocities). :func:`window_study` runs the LQR from each
window's start ``x_0`` toward a goal through the true clipped closed loop and reports how
far it gets: the share of the observed displacement ``x_5 - x_0`` it covers (angles), the
distance from ``x_5`` where it ends, and the fingertip's distance to the target after the
window, for the Observed-State goal and for OHIO's relabelled goal of the same window.
:func:`fingertip_distance` traces one deployed episode.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from ohio_opt import HighLevelDataset, Trajectories
from ohio_opt.models.reacher_lqr import ReacherLQR

from .collect import rollout
from .env import controller_state, fingertip, target_position
from .features import raw_observations
from .inverses import reacher_inverse

__all__ = [
    "APPROACH_DISTANCE",
    "closed_loop_end",
    "window_study",
    "fingertip_distance",
    "raw_observations",
    "absolute_goal_policy",
    "observed_state_study",
]

#: Windows that start with the fingertip at least this far (m) from the target are the
#: approach (the arm still has to move; most of an expert's windows sit at the target).
APPROACH_DISTANCE = 0.05


def closed_loop_end(x0: Any, goals: Any, lqr: ReacherLQR | None = None) -> np.ndarray:
    """``x_5`` of the true clipped closed loop (gains of the linearisation at ``x_0``)."""
    lqr = lqr or ReacherLQR()
    truth = reacher_inverse("gauss_newton", lqr)
    x0 = np.asarray(x0, dtype=float)
    return np.asarray(truth.inverse.forward(x0, goals, params=truth.params(x0)))


def window_study(
    trajectories: Trajectories, dataset: HighLevelDataset, lqr: ReacherLQR | None = None,
    min_tip: float = 0.0,
) -> dict[str, float]:
    """Medians over the windows of ``dataset`` (relabelled from ``trajectories``) that start
    with the fingertip at least ``min_tip`` (m) from the target.

    Keys: ``observed_step`` (|x_5 - x_0| over the angles, rad), ``os_progress`` and
    ``goal_progress`` (share of that step the LQR covers toward the Observed-State goal and
    toward the dataset's goal: the reached angles projected on the observed steps, summed
    over windows, over the steps' summed squares, so windows at rest weigh nothing),
    ``os_miss`` and ``goal_miss`` (|x̂_5 - x_5| over the 4 state entries), ``os_goal_offset``
    and ``goal_offset`` (|z - x_0| over the angles), and the fingertip's distance to the
    target at ``x_0`` (``tip_start``), at the observed ``x_5`` (``tip_observed``) and at the
    LQR's ``x̂_5`` (``tip_os``, ``tip_goal``), in metres.
    """
    lqr = lqr or ReacherLQR()
    starts = np.asarray(dataset.start_index, dtype=int)
    far = np.linalg.norm(trajectories.observations[starts, 2:4], axis=1) >= min_tip
    starts = starts[far]
    if starts.size == 0:
        return {"windows": 0.0}
    x0 = controller_state(trajectories.observations[starts])
    x5 = controller_state(trajectories.next_observations[starts + lqr.horizon - 1])
    target = target_position(trajectories.observations[starts])
    step = x5[:, :2] - x0[:, :2]
    norm2 = np.maximum(np.sum(step**2, axis=1), 1e-12)
    out: dict[str, float] = {"windows": float(starts.size),
                             "observed_step": float(np.median(np.sqrt(norm2)))}

    def tip(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(fingertip(x[:, :2]) - target, axis=1)

    out["tip_start"], out["tip_observed"] = float(np.median(tip(x0))), float(np.median(tip(x5)))
    for name, goals in (("os", x5), ("goal", np.asarray(dataset.goals, dtype=float)[far])):
        reached = closed_loop_end(x0, goals, lqr)
        out[f"{name}_progress"] = float(
            np.sum((reached[:, :2] - x0[:, :2]) * step) / np.sum(norm2))
        out[f"{name}_miss"] = float(np.median(np.linalg.norm(reached - x5, axis=1)))
        out[f"{name}_goal_offset" if name == "os" else "goal_offset"] = float(np.median(
            np.linalg.norm(goals[:, :2] - x0[:, :2], axis=1)))
        out[f"tip_{name}"] = float(np.median(tip(reached)))
    return out


def fingertip_distance(agent: Any, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Fingertip-to-target distance (m) and reward at each of one episode's 1000 steps of
    a batched agent (:func:`~.experts.lqr_agent`'s or :func:`~.experts.flat_agent`'s)."""
    data = rollout(agent, [seed])
    return np.linalg.norm(data["next_observations"][0, :, 2:4], axis=1), data["rewards"][0]


def absolute_goal_policy(bc: Any) -> Any:
    """High-level policy of a BC trained on absolute goals scaled by ``GOAL_BOUNDS``,
    from raw observations: the research code's parameterisation."""
    from ohio_opt import datasets

    from .inverses import GOAL_BOUNDS

    lo, hi = GOAL_BOUNDS

    def policy(obs: np.ndarray) -> np.ndarray:
        out = np.asarray(bc.act(np.asarray(obs, dtype=float), deterministic=True), dtype=float)
        return datasets.unscale(out, lo, hi)

    return policy


def observed_state_study(
    trajectories: Trajectories, eval_seeds: list[int], bc_steps: int = 5000, seed: int = 0,
    lqr: ReacherLQR | None = None, trace_seed: int | None = None, alternatives: bool = False,
) -> dict[str, Any]:
    """OHIO (numerical inverse) against Observed State on one hierarchical dataset.

    For each goal source, BC as in Table 1 (goal relative to ``x_0`` from
    ``policy_features``) and BC as the research code parameterises it (absolute goal
    scaled by ``GOAL_BOUNDS`` from the raw observation), deployed with the LQR on
    ``eval_seeds``. Returns per variant the returns, the median number of steps to the
    first reward, the training error of the BC's goal (angles, rad, median over windows)
    and the fingertip trace of ``trace_seed`` (default the first evaluation seed); plus
    :func:`window_study` for both goal sources. ``alternatives`` adds two other readings
    of "the observed state as goal" (relative BC only): the state one step later, and the
    angles 5 steps later at rest (zero velocity).
    """
    from ohio_opt import datasets

    from .experiment import goal_offsets, goal_policy, train_bc
    from .experts import lqr_agent
    from .inverses import GOAL_BOUNDS, observed_state_dataset, relabel_reacher

    lqr = lqr or ReacherLQR()
    lo, hi = GOAL_BOUNDS
    sources: dict[str, Any] = {"OHIO numerical": relabel_reacher(trajectories,
                                                 reacher_inverse("gauss_newton", lqr)),
               "Observed State": observed_state_dataset(trajectories, lqr.horizon)}
    out: dict[str, Any] = {
        "windows": window_study(trajectories, sources["OHIO numerical"], lqr),
        "approach_windows": window_study(trajectories, sources["OHIO numerical"], lqr,
                                         min_tip=APPROACH_DISTANCE),
        "variants": {}}
    trace = eval_seeds[0] if trace_seed is None else trace_seed
    if alternatives:
        os_ = sources["Observed State"]
        starts = np.asarray(os_.start_index, dtype=int)
        one_step = controller_state(trajectories.next_observations[starts])
        at_rest = np.concatenate([os_.goals[:, :2], np.zeros_like(os_.goals[:, 2:])], axis=1)
        sources["Observed State x_1"] = SimpleNamespace(observations=os_.observations,
                                                        goals=one_step)
        sources["Observed State (q_5, v = 0)"] = SimpleNamespace(
            observations=os_.observations, goals=at_rest)
    for name, ds in sources.items():
        x0 = controller_state(ds.observations)
        variants: dict[str, tuple[Any, str | None]] = {
            "relative": (train_bc(ds.observations, goal_offsets(ds), bc_steps, seed), None)}
        if not isinstance(ds, SimpleNamespace):
            variants["absolute, raw observation"] = (train_bc(
                ds.observations, np.clip(datasets.scale(ds.goals, lo, hi), -1.0, 1.0),
                bc_steps, seed, features=raw_observations), "absolute")
        for vname, (bc, kind) in variants.items():
            policy = goal_policy(bc) if kind is None else absolute_goal_policy(bc)
            goals = policy(ds.observations)
            seeds = list(eval_seeds) if trace in eval_seeds else [*eval_seeds, trace]
            data = rollout(lqr_agent(policy, lqr), seeds)
            i = seeds.index(trace)
            dist = np.linalg.norm(data["next_observations"][i, :, 2:4], axis=1)
            rew = data["rewards"][i]
            data = {k: v[: len(eval_seeds)] for k, v in data.items()}
            returns = data["rewards"].sum(axis=1)
            hit = data["rewards"] > 0
            first = np.where(hit.any(axis=1), hit.argmax(axis=1), hit.shape[1])
            out["variants"][f"{name} / {vname}"] = {
                "returns": returns.tolist(),
                "steps_to_first_reward": float(np.median(first)),
                "goal_error": float(np.median(np.linalg.norm(goals[:, :2] - ds.goals[:, :2],
                                                             axis=1))),
                "goal_offset": float(np.median(np.linalg.norm(ds.goals[:, :2] - x0[:, :2],
                                                              axis=1))),
                "trace": dist.tolist(), "trace_rewards": rew.tolist(),
            }
    return out
