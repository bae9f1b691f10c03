"""Online SAC experts on reacher (hard), as the paper trains them: flat and hierarchical.

- ``flat``: SAC on the torques, one interaction per control step (1000 per episode).
- ``hierarchical``: SAC on the goal ``z = x + s ⊙ a`` (joint angles and velocities relative
  to the state ``x`` where the high-level step begins, ``a ∈ [-1, 1]^4``, ``s`` =
  :data:`GOAL_SCALE`), tracked for 5 control steps by the finite-horizon LQR linearised at
  ``x`` (the same controller the HR data is inverted with); one interaction per high-level
  step (200 per episode), its reward the sum of the 5 rewards.

Settings are the paper's: MLPs 2 × 256, Adam lr 1e-3 for actor and critics, γ 0.97, batch
100, fixed entropy temperature 0.3, polyak τ 0.005, one gradient update per interaction,
after :data:`WARMUP_INTERACTIONS` interactions with uniform random actions. The networks
see :func:`~ohio_opt.problems.reacher.features.policy_features` (``cos q``, ``sin q``,
``to_target``, velocities), not the raw unbounded shoulder angle. Training episodes use
the task seeds ``TRAIN_SEED_STREAM``; the learning curve's deterministic evaluations use
:data:`CURVE_EVAL_EPISODES` fixed episodes of another stream.

Training is resumable: every ``checkpoint_episodes`` episodes (and when ``max_minutes`` is
reached) the SAC state (networks, optimiser, RNGs), the replay buffer, this loop's
counters and RNG state and the learning curve go to a new checkpoint folder, and a
``latest`` file is switched to it atomically. Running the same command again continues
from there (with a smaller ``--steps``, down to the steps already done, it ends there);
the finished expert is ``<dir>/<kind>/expert.pt`` (``SAC.save``).

    python -m ohio_opt.problems.reacher.train_experts --kind flat --steps 400000
    python -m ohio_opt.problems.reacher.train_experts --kind hierarchical --steps 1000000

``--steps`` counts control steps (environment steps) for both kinds; the hierarchical
expert makes one update per 5 of them. The default folder is ``~/.cache/ohio-opt/reacher``.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt.errors import InputError
from ohio_opt.models.reacher_lqr import ReacherLQR

from .collect import deploy, episode_seeds
from .env import EPISODE_STEPS, ReacherEnv, controller_state
from .experts import flat_agent, lqr_agent
from .features import policy_features

__all__ = [
    "KINDS",
    "GOAL_SCALE",
    "WARMUP_INTERACTIONS",
    "ExpertTrainingConfig",
    "sac_config",
    "train_expert",
    "load_expert",
    "expert_agent",
    "read_curve",
    "default_directory",
]

log = logging.getLogger(__name__)

KINDS = ("flat", "hierarchical")
#: Scale of the hierarchical expert's goal offsets from ``x``: ±π rad for the angles,
#: ±10 rad/s for the velocities (the LQR saturates the torques well inside this range).
GOAL_SCALE = np.array([np.pi, np.pi, 10.0, 10.0])
#: Interactions with uniform random actions before the first update (5 flat episodes;
#: 5 hierarchical episodes' worth of high-level steps).
WARMUP_INTERACTIONS = {"flat": 5000, "hierarchical": 1000}
#: Task-seed streams (see ``collect.episode_seeds``) of training and of the curve's evaluation.
TRAIN_SEED_STREAM = 500
CURVE_EVAL_STREAM = 600
CURVE_EVAL_EPISODES = 5
OBS_FEATURES = 8
CURVE_FIELDS = ("episode", "env_steps", "updates", "seconds", "return", "eval_return")


def default_directory() -> Path:
    """``$OHIO_OPT_CACHE/reacher`` or ``~/.cache/ohio-opt/reacher``."""
    root = os.environ.get("OHIO_OPT_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "ohio-opt") / "reacher"


@dataclass(frozen=True)
class ExpertTrainingConfig:
    """One expert's online training."""

    kind: str = "flat"
    """``"flat"`` or ``"hierarchical"``."""
    steps: int = 400_000
    """Control (environment) steps in total; rounded up to whole episodes."""
    seed: int = 0
    """SAC's seed (initialisation, action sampling) and this loop's (replay sampling)."""
    checkpoint_episodes: int = 20
    """Episodes between checkpoints."""
    eval_episodes: int = 20
    """Episodes between deterministic evaluations on the learning curve (0: none)."""
    batch_size: int = 100
    hidden: int = 256

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"kind must be one of {KINDS}, got {self.kind!r}.")
        if self.steps < EPISODE_STEPS:
            raise InputError(f"steps must be at least one episode ({EPISODE_STEPS}), got "
                             f"{self.steps}.")
        if self.checkpoint_episodes < 1 or self.eval_episodes < 0:
            raise InputError("checkpoint_episodes must be >= 1 and eval_episodes >= 0.")

    @property
    def episodes(self) -> int:
        return -(-self.steps // EPISODE_STEPS)

    @property
    def interactions_per_episode(self) -> int:
        return EPISODE_STEPS // (ReacherLQR().horizon if self.kind == "hierarchical" else 1)

    @property
    def action_dim(self) -> int:
        return 4 if self.kind == "hierarchical" else 2


def sac_config(cfg: ExpertTrainingConfig) -> Any:
    """The paper's SAC settings."""
    from ohio_opt.rl import NetworkConfig, SACConfig

    return SACConfig(
        batch_size=cfg.batch_size, seed=cfg.seed, normalize_observations=False,
        network=NetworkConfig(hidden_dims=(cfg.hidden, cfg.hidden)),
        actor_learning_rate=1e-3, critic_learning_rate=1e-3, discount=0.97,
        temperature=0.3, target_update_rate=0.005, log_interval=10**9,
    )


def _goal(obs: np.ndarray, a: np.ndarray) -> np.ndarray:
    return controller_state(obs) + np.asarray(a, dtype=float) * GOAL_SCALE


class _Run:
    """The loop's state: replay buffer, counters, RNG, learning curve."""

    def __init__(self, cfg: ExpertTrainingConfig) -> None:
        n = cfg.episodes * cfg.interactions_per_episode
        self.obs = np.zeros((n, OBS_FEATURES), np.float32)
        self.next_obs = np.zeros((n, OBS_FEATURES), np.float32)
        self.actions = np.zeros((n, cfg.action_dim), np.float32)
        self.rewards = np.zeros(n, np.float32)
        self.size = 0
        self.episode = 0
        self.seconds = 0.0
        self.rng = np.random.default_rng(cfg.seed)
        self.curve: list[dict[str, float]] = []

    def save(self, folder: Path) -> None:
        np.savez(folder / "replay.npz", obs=self.obs[: self.size],
                 next_obs=self.next_obs[: self.size], actions=self.actions[: self.size],
                 rewards=self.rewards[: self.size])
        state = {"size": self.size, "episode": self.episode, "seconds": self.seconds,
                 "rng": self.rng.bit_generator.state, "curve": self.curve}
        (folder / "state.json").write_text(json.dumps(state))

    def load(self, folder: Path) -> None:
        state = json.loads((folder / "state.json").read_text())
        with np.load(folder / "replay.npz") as z:
            k = int(state["size"])
            self.obs[:k], self.next_obs[:k] = z["obs"], z["next_obs"]
            self.actions[:k], self.rewards[:k] = z["actions"], z["rewards"]
        self.size, self.episode = k, int(state["episode"])
        self.seconds = float(state["seconds"])
        self.rng.bit_generator.state = state["rng"]
        self.curve = list(state["curve"])


def expert_agent(sac: Any, kind: str, deterministic: bool = True,
                 lqr: ReacherLQR | None = None) -> Any:
    """The batched agent of a trained SAC expert: :func:`~.experts.flat_agent` (``flat``)
    or :func:`~.experts.lqr_agent` (``hierarchical``, its goals tracked by ``lqr``)."""
    if kind not in KINDS:
        raise InputError(f"kind must be one of {KINDS}, got {kind!r}.")

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(sac.act(policy_features(obs).astype(np.float32),
                                  deterministic=deterministic), dtype=float)

    if kind == "flat":
        return flat_agent(act)
    return lqr_agent(lambda obs: _goal(obs, act(obs)), lqr)


def _evaluate(sac: Any, kind: str) -> float:
    seeds = episode_seeds(CURVE_EVAL_EPISODES, CURVE_EVAL_STREAM)
    return float(deploy(expert_agent(sac, kind), seeds).mean)


def _write_curve(path: Path, curve: list[dict[str, float]]) -> None:
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
        w.writeheader()
        w.writerows(curve)
    os.replace(tmp, path)


def read_curve(folder: Path) -> list[dict[str, float]]:
    """The learning curve (one row per episode) of a training folder ``<dir>/<kind>``."""
    with (Path(folder) / "curve.csv").open() as f:
        return [{k: float(v) if v != "" else float("nan") for k, v in row.items()}
                for row in csv.DictReader(f)]


def _checkpoint(folder: Path, sac: Any, run: _Run, cfg: ExpertTrainingConfig) -> None:
    ck = folder / f"checkpoint-{run.episode:06d}"
    if ck.exists():
        shutil.rmtree(ck)
    ck.mkdir(parents=True)
    sac.save(ck / "sac.pt")
    run.save(ck)
    (ck / "config.json").write_text(json.dumps(asdict(cfg)))
    latest = folder / "latest"
    previous = latest.read_text().strip() if latest.exists() else None
    tmp = folder / "latest.tmp"
    tmp.write_text(ck.name)
    os.replace(tmp, latest)
    _write_curve(folder / "curve.csv", run.curve)
    if previous and previous != ck.name and (folder / previous).exists():
        shutil.rmtree(folder / previous)


def _step_episode(env: ReacherEnv, sac: Any, run: _Run, cfg: ExpertTrainingConfig,
                  lqr: ReacherLQR, warmup: int) -> float:
    """One training episode; returns its return."""
    obs, _ = env.reset(seed=episode_seeds(run.episode + 1, TRAIN_SEED_STREAM)[-1])
    total = 0.0
    horizon = lqr.horizon if cfg.kind == "hierarchical" else 1
    for _ in range(cfg.interactions_per_episode):
        feat = policy_features(obs).astype(np.float32)
        if run.size < warmup:
            a = run.rng.uniform(-1.0, 1.0, cfg.action_dim).astype(np.float32)
        else:
            a = np.asarray(sac.act(feat, deterministic=False), dtype=np.float32)
        reward = 0.0
        if cfg.kind == "flat":
            obs, reward, _, _, _ = env.step(a)
        else:
            x = controller_state(obs)[None]
            z = _goal(obs, a)[None]
            gains = lqr.gains_at(x)
            for k in range(horizon):
                u = lqr.act(controller_state(obs)[None], z, gains[:, k])[0]
                obs, r, _, _, _ = env.step(u)
                reward += r
        i = run.size
        run.obs[i], run.actions[i], run.rewards[i] = feat, a, reward
        run.next_obs[i] = policy_features(obs)
        run.size += 1
        total += reward
        if run.size >= warmup:
            idx = run.rng.integers(0, run.size, cfg.batch_size)
            sac.update({"observations": run.obs[idx], "actions": run.actions[idx],
                        "rewards": run.rewards[idx], "next_observations": run.next_obs[idx],
                        "terminals": np.zeros(cfg.batch_size, np.float32)})
    return total


def train_expert(cfg: ExpertTrainingConfig, directory: Path | None = None,
                 max_minutes: float | None = None, warmup: int | None = None) -> Path:
    """Train (or resume training) one expert; returns its folder ``<directory>/<kind>``.

    ``max_minutes`` stops at the first episode boundary past that wall time (this run's),
    checkpointing there; run again to continue. When every episode is done the expert is
    written to ``expert.pt`` beside ``curve.csv``. ``warmup`` overrides
    :data:`WARMUP_INTERACTIONS` (tests).
    """
    from ohio_opt.rl import SAC

    folder = Path(directory or default_directory()) / cfg.kind
    folder.mkdir(parents=True, exist_ok=True)
    warm = WARMUP_INTERACTIONS[cfg.kind] if warmup is None else int(warmup)
    sac = SAC(sac_config(cfg), (OBS_FEATURES,), (cfg.action_dim,))
    run = _Run(cfg)
    latest = folder / "latest"
    if latest.exists():
        ck = folder / latest.read_text().strip()
        saved = json.loads((ck / "config.json").read_text())
        if saved != {**saved, **{k: v for k, v in asdict(cfg).items() if k != "steps"}}:
            raise InputError(
                f"{folder} holds a run with settings {saved}; resume it with those settings "
                "(only --steps may change) or pass another --dir.")
        done = json.loads((ck / "state.json").read_text())["episode"]
        if done > cfg.episodes:
            raise InputError(
                f"{folder} already holds {done} episodes ({done * EPISODE_STEPS} steps); pass "
                f"--steps of at least that to resume it (that many ends it there).")
        sac.load(ck / "sac.pt")
        run.load(ck)
        log.info("resumed %s at episode %d (%d interactions)", folder, run.episode, run.size)
    lqr = ReacherLQR()
    env = ReacherEnv(seed=0)
    t0 = time.perf_counter()
    base = run.seconds
    stopped = False
    while run.episode < cfg.episodes:
        ret = _step_episode(env, sac, run, cfg, lqr, warm)
        run.episode += 1
        run.seconds = base + time.perf_counter() - t0
        ev = (_evaluate(sac, cfg.kind) if cfg.eval_episodes and (
            run.episode % cfg.eval_episodes == 0 or run.episode == cfg.episodes)
              else float("nan"))
        run.curve.append({"episode": run.episode, "env_steps": run.episode * EPISODE_STEPS,
                          "updates": sac.total_updates, "seconds": round(run.seconds, 1),
                          "return": ret, "eval_return": ev})
        log.info("%s episode %d: return %.0f, eval %.1f, %d updates, %.0f s", cfg.kind,
                 run.episode, ret, ev, sac.total_updates, run.seconds)
        out_of_time = max_minutes is not None and time.perf_counter() - t0 > 60 * max_minutes
        if run.episode % cfg.checkpoint_episodes == 0 or run.episode == cfg.episodes or \
                out_of_time:
            _checkpoint(folder, sac, run, cfg)
        if out_of_time and run.episode < cfg.episodes:
            stopped = True
            break
    if not stopped:
        sac.save(folder / "expert.pt")
        (folder / "expert.json").write_text(json.dumps(
            {**asdict(cfg), "episodes": run.episode, "env_steps": run.episode * EPISODE_STEPS,
             "updates": sac.total_updates, "seconds": run.seconds}))
    return folder


def load_expert(path: Path) -> Any:
    """A SAC expert from ``expert.pt`` or a checkpoint's ``sac.pt``."""
    from ohio_opt.rl import SAC

    return SAC.from_checkpoint(path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", choices=KINDS, required=True)
    parser.add_argument("--steps", type=int, required=True, help="control steps in total")
    parser.add_argument("--dir", type=Path, default=None, help="training folder (default "
                        "~/.cache/ohio-opt/reacher)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="stop (checkpointed) after this wall time; rerun to continue")
    parser.add_argument("--checkpoint-episodes", type=int, default=20)
    parser.add_argument("--eval-episodes", type=int, default=20,
                        help="episodes between deterministic evaluations (0: none)")
    parser.add_argument("--hidden", type=int, default=256,
                        help="width of the 2 hidden layers (the paper: 256)")
    parser.add_argument("--warmup", type=int, default=None,
                        help="random interactions before learning (default: 5000 flat, "
                        "1000 hierarchical)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    cfg = ExpertTrainingConfig(kind=args.kind, steps=args.steps, seed=args.seed,
                               checkpoint_episodes=args.checkpoint_episodes,
                               eval_episodes=args.eval_episodes, hidden=args.hidden)
    folder = train_expert(cfg, args.dir, args.max_minutes, args.warmup)
    log.info("%s expert: %s", cfg.kind, folder)


if __name__ == "__main__":
    main()
