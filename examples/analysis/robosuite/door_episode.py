"""One Door episode under a modified controller: IQL, OHIO and the scripted expert.

Usage (344 s on the shared 2-core machine at load 5-8, with the OHIO targets cached)::

    OMP_NUM_THREADS=1 python examples/analysis/robosuite/door_episode.py \
        [--setting "modified damping"] [--seed 0] \
        [--out results/robosuite/door_modified_damping.png]

``--out`` defaults to ``results/robosuite/door_modified_damping.png`` under the repository
root, wherever the script is run from.

Reproduces, for one evaluation reset, what the table's Door cells of ``--setting`` measure
(``ohio run robosuite --preset reduced``): the reduced preset's Door dataset (scripted
expert under the original OSC, 4 noise levels × 5 episodes), IQL on the raw commands and
OHIO (IQL on the commands recovered for the deployed controller), each trained for the
preset's 2,000 updates with IQL seed ``--seed``, then deployed through robosuite's OSC with
the setting's gains on the first evaluation reset of that seed's cells (``eval_seed``),
with the noise-free scripted expert on the same reset. The figure shows, per control step,
the door's hinge angle (success above 0.3 rad) and the distance from the gripper to the
handle. Each learner's return is checked against ``deploy`` on the same reset.

``--data`` / ``--ohio-targets`` reuse a saved dataset (``Trajectories.save``) and saved
OHIO targets (``np.savez`` of ``training_targets``' dict); without them the dataset is
collected and relabelled here (the relabelling of 10,000 windows takes minutes to tens
of minutes) and saved under ``--cache`` for the next run.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt.agent import HierarchicalAgent
from ohio_opt.problems.robosuite.env import CONTROLLER_SETTINGS, HORIZON, RobosuiteEnv
from ohio_opt.problems.robosuite.experiment import (
    PRESETS,
    EnvOSC,
    collect_dataset,
    config_of,
    deploy,
    eval_seed,
    train_iql,
    training_targets,
)
from ohio_opt.problems.robosuite.experts import make_expert

RESULTS = Path(__file__).resolve().parents[3] / "results" / "robosuite"
#: robosuite's Door success: hinge angle above this (rad).
OPEN_ANGLE = 0.3


class TracedDoor(RobosuiteEnv):
    """Door whose infos carry the hinge angle and the gripper-to-handle distance."""

    def _trace(self, info: dict[str, Any]) -> dict[str, Any]:
        env = self.robosuite_env
        info["hinge"] = float(env.sim.data.qpos[env.hinge_qpos_addr])
        info["handle_distance"] = float(np.linalg.norm(env._gripper_to_handle))
        return info

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = super().reset(**kwargs)
        return obs, self._trace(info)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, term, trunc, info = super().step(action)
        return obs, reward, term, trunc, self._trace(info)


class ExpertAgent:
    """The noise-free scripted expert, bound to each environment the factory makes."""

    name = "expert"

    def __init__(self) -> None:
        self.expert: Any = None

    def bind(self, env: RobosuiteEnv) -> RobosuiteEnv:
        self.expert = make_expert(env)
        return env

    def reset(self, seed: int | None = None) -> None:
        if self.expert is not None:
            self.expert.reset(None)

    def act(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(self.expert.act(observation))


def run_episode(agent: Any, setting: str, seed: int, horizon: int,
                bind: Any = None) -> tuple[float, np.ndarray, np.ndarray]:
    """One episode of ``agent`` on reset ``seed``: return, hinge angles, handle distances."""

    def make() -> RobosuiteEnv:
        env = TracedDoor("Door", CONTROLLER_SETTINGS[setting], horizon=horizon, seed=seed)
        return bind(env) if bind is not None else env

    result = oo.evaluate(agent, make, 1, seed, record_infos=True, max_steps=horizon)
    infos = result.episode_infos[0]
    hinge = np.array([i["hinge"] for i in infos])
    dist = np.array([i["handle_distance"] for i in infos])
    return float(result.returns[0]), hinge, dist


def learner_agent(policy: Any) -> HierarchicalAgent:
    """The deployed agent of the table's cells (``experiment.deploy``): one goal per step."""
    return HierarchicalAgent(policy, EnvOSC(), 1, goal_low=-np.ones(7), goal_high=np.ones(7))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--setting", default="modified damping", choices=list(CONTROLLER_SETTINGS))
    parser.add_argument("--seed", type=int, default=0, help="IQL seed (its cells' resets)")
    parser.add_argument("--cache", type=Path,
                        default=Path(os.environ.get("OHIO_CACHE", "~/.cache/ohio-opt")).expanduser()
                        / "robosuite" / "Door")
    parser.add_argument("--data", type=Path, default=None, help="saved Door Trajectories")
    parser.add_argument("--ohio-targets", type=Path, default=None,
                        help="saved OHIO targets for --setting (npz)")
    parser.add_argument("--out", type=Path, default=RESULTS / "door_modified_damping.png")
    args = parser.parse_args()
    cfg = config_of(PRESETS["reduced"])
    tag = args.setting.replace(" ", "_")
    t0 = time.perf_counter()

    data_path = args.data or args.cache / "Door_data.npz"
    if data_path.exists():
        traj = oo.Trajectories.load(data_path)
    else:
        traj = collect_dataset("Door", cfg)
        args.cache.mkdir(parents=True, exist_ok=True)
        traj.save(data_path)
    targets_path = args.ohio_targets or args.cache / f"targets_OHIO_{tag}.npz"
    if targets_path.exists():
        with np.load(targets_path) as f:
            ohio_targets = {k: f[k] for k in f.files}
    else:
        ohio_targets = training_targets(traj, "OHIO", CONTROLLER_SETTINGS[args.setting])
        np.savez(targets_path, **ohio_targets)
    iql_targets = training_targets(traj, "IQL")

    seed = eval_seed(args.seed)
    policies = {"IQL": train_iql(iql_targets, "Door", args.seed, cfg.iql_steps),
                "OHIO": train_iql(ohio_targets, "Door", args.seed, cfg.iql_steps)}
    curves: dict[str, tuple[float, np.ndarray, np.ndarray]] = {}
    for name, policy in policies.items():
        curves[name] = run_episode(learner_agent(policy), args.setting, seed, HORIZON)
        check = float(deploy(policy, "Door", args.setting, 1, seed).returns[0])
        if abs(check - curves[name][0]) > 1e-6 * max(1.0, abs(check)):
            raise RuntimeError(f"{name}: traced return {curves[name][0]} != deploy's {check}")
    expert = ExpertAgent()
    curves["expert"] = run_episode(expert, args.setting, seed, HORIZON, bind=expert.bind)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dt = 1.0 / 100  # control steps per second (env.CONTROL_FREQ)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharex=True)
    colours = {"IQL": "tab:red", "OHIO": "tab:blue", "expert": "0.4"}
    for name, (ret, hinge, dist) in curves.items():
        t = np.arange(len(hinge)) * dt
        label = f"{name} (return {ret:.0f})"
        style = "--" if name == "expert" else "-"
        axes[0].plot(t, hinge, style, color=colours[name], label=label)
        axes[1].plot(t, dist, style, color=colours[name], label=label)
    axes[0].axhline(OPEN_ANGLE, color="k", lw=0.8, ls=":")
    axes[0].set_ylabel("door hinge angle (rad)")
    axes[1].set_ylabel("gripper to handle (m)")
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=8)
    fig.suptitle(f"Door, {args.setting} OSC at deployment (data under the original OSC); "
                 f"IQL seed {args.seed}, reset {seed}", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    summary = {name: {"return": round(c[0], 2), "max_hinge": round(float(c[1].max()), 3),
                      "opened": bool(c[1].max() > OPEN_ANGLE),
                      "min_handle_distance": round(float(c[2].min()), 3)}
               for name, c in curves.items()}
    print(json.dumps({"setting": args.setting, "seed": args.seed, "reset": seed,
                      "seconds": round(time.perf_counter() - t0, 1), **summary}))


if __name__ == "__main__":
    main()
