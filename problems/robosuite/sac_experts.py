"""Online SAC experts for Lift and Door under the original OSC; their replay buffers are data.

The paper's robosuite datasets are the replay buffers of online SAC trained under the
original controller (``OSC_POSE``, kp 150, damping ratio 1): Lift 2,000 episodes (1M
transitions), Door 1,500 (750k), horizon 500. This module trains those agents in
:class:`~ohio_opt.problems.robosuite.env.RobosuiteEnv` (100 Hz control, 5 physics substeps
per command: the paper's T = 5; shaped rewards; time limits are not terminals) and keeps
every transition with what the OSC's inverse needs, so :func:`replay_trajectories` gives
the same fields as :func:`~ohio_opt.problems.robosuite.collect.collect` and the same
relabelling path applies.

SAC settings: the paper's appendix states MLPs 2 × 256, Adam lr 1e-3, γ 0.97, batch 100,
entropy temperature 0.3, polyak τ 0.005, one gradient update per environment step; all are
kept but the temperature, which by default starts at 0.3 and is tuned toward the target
entropy ``-7`` (``-dim A``, Haarnoja et al. 2018b) with lr 1e-3 (``fixed_temperature=True``
keeps the fixed 0.3). Why: under a fixed 0.3 the Lift policy stayed uniform. Measured
after 300 episodes (150k steps, 150k updates) of the fixed setting: the policy's entropy
4.77 nats (the uniform command's is 7 ln 2 = 4.85), its samples' standard deviation 0.59
per axis (uniform: 0.58), the deterministic command about 0 (mean |a| 0.02); the critic's
Q ≈ 48, which is the entropy bonus 0.3 × 4.8 / (1 − 0.97) ≈ 48, while the shaped rewards
of that data average 0.05 per step (at most 1): the bonus outweighs the reward about
thirty-fold, and the training return (about 20 per episode, a random policy's) and the
deterministic evaluation (about 10) did not rise. Not stated by the paper, ours:
:data:`WARMUP_STEPS` uniform random commands before the first update; raw observations (no
normalisation); the action is the 7-D command (6 pose axes and the gripper) in
``[-1, 1]``. The loop is this module's,
around ``SAC.act`` and ``SAC.update_sampled`` (``SAC.train_online`` keeps its replay and
its sampling RNG to itself, so it cannot be checkpointed).

Training episode ``i`` resets robosuite with seed ``TRAIN_SEED_STREAM * SEED_STRIDE + i``;
the learning curve's deterministic evaluations use the fixed resets
:func:`evaluation_seeds` (another stream), every ``eval_every`` episodes.

Resumable. At episode boundaries, every ``checkpoint_minutes`` of wall time (and at the end
or when ``max_minutes`` is reached) the run writes, each file atomically:

* ``replay/episodes-<first>-<end>.npz``: the transitions of the episodes since the last
  checkpoint (all fields, float64 as the simulator gave them), written once;
* ``checkpoint.pt``: SAC's state (networks, optimiser, update counter, torch RNGs), this
  loop's numpy RNG, robosuite's RNG, counters, the list of replay chunks and the learning
  curve; a chunk on disk that the checkpoint does not list (a kill between the two writes)
  is deleted on resume;
* ``curve.csv`` (one row per episode) and ``replay.json`` (the chunks' sha256).

Running the same command again resumes from ``checkpoint.pt``; with one thread the resumed
run is bitwise the uninterrupted one (same replay, same parameters). ``episodes`` may grow
between calls, no other setting may change. When every episode is done the agent goes to
``expert.pt`` (``SAC.save``). The folder is ``cache_root() / "robosuite_sac" / <task>``, or
``<task>-<controller>`` for an expert trained under a modified OSC (``--controller``; the
paper's Door expert appendix has one per setting).

    python -m ohio_opt.problems.robosuite.sac_experts --task Lift
    python -m ohio_opt.problems.robosuite.sac_experts --task Lift --measure 2000
    python -m ohio_opt.problems.robosuite.sac_experts --task Lift --export DIR
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import gc
import hashlib
import io
import json
import logging
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt import Trajectories
from ohio_opt._files import atomic_write
from ohio_opt.errors import InputError

from .collect import SEED_STRIDE
from .env import CONTROLLER_SETTINGS, HORIZON, TASKS, RobosuiteEnv

__all__ = [
    "TASK_EPISODES",
    "WARMUP_STEPS",
    "TRAIN_SEED_STREAM",
    "EVAL_SEED_STREAM",
    "CURVE_FIELDS",
    "REPLAY_FIELDS",
    "SACExpertConfig",
    "run_name",
    "sac_config",
    "default_directory",
    "evaluation_seeds",
    "train_sac_expert",
    "replay_trajectories",
    "replay_checksums",
    "read_curve",
    "load_expert",
    "measure_throughput",
    "export_results",
]

log = logging.getLogger(__name__)

#: The paper's training length per task (episodes of :data:`HORIZON` steps).
TASK_EPISODES = {"Lift": 2000, "Door": 1500}
#: Environment steps with uniform random commands before the first update (10 episodes).
WARMUP_STEPS = 5000
#: Seed streams (``stream * SEED_STRIDE + i``) of the training and the evaluation resets.
TRAIN_SEED_STREAM = 700
EVAL_SEED_STREAM = 800
CURVE_FIELDS = ("episode", "env_steps", "updates", "seconds", "return", "success",
                "eval_return", "eval_success", "temperature", "entropy", "q_mean")
#: Per-transition fields of the replay chunks (``collect``'s, with ``actions`` the torques).
REPLAY_FIELDS = ("observations", "actions", "rewards", "next_observations", "commands",
                 "substep_states", "initial_joints", "success")
_CHECKPOINT = "checkpoint.pt"


def default_directory() -> Path:
    """``cache_root() / "robosuite_sac"``: the parent of the per-task training folders."""
    from ohio_opt.experiments import cache_root

    return cache_root() / "robosuite_sac"


def evaluation_seeds(n: int) -> np.ndarray:
    """The robosuite seeds of the ``n`` fixed evaluation resets."""
    return EVAL_SEED_STREAM * SEED_STRIDE + np.arange(n)


def _positive_int(name: str, value: Any, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}.")


@dataclasses.dataclass(frozen=True)
class SACExpertConfig:
    """One online SAC expert's training (defaults: the paper's settings for Lift)."""

    task: str = "Lift"
    """``"Lift"`` or ``"Door"``."""
    episodes: int | None = None
    """Training episodes; ``None`` for the paper's :data:`TASK_EPISODES`."""
    seed: int = 0
    """SAC's seed (initialisation, action sampling), this loop's (replay sampling, warmup
    commands) and robosuite's construction seed."""
    horizon: int = HORIZON
    hidden: int = 256
    batch_size: int = 100
    learning_rate: float = 1e-3
    discount: float = 0.97
    temperature: float = 0.3
    """The entropy temperature (the initial one unless ``fixed_temperature``)."""
    fixed_temperature: bool = False
    """Keep ``temperature`` fixed (the paper's statement) instead of tuning it toward the
    target entropy ``-dim A``."""
    target_update_rate: float = 0.005
    warmup_steps: int = WARMUP_STEPS
    eval_every: int = 20
    """Episodes between deterministic evaluations on the learning curve (0: none)."""
    eval_episodes: int = 5
    """Fixed evaluation resets per evaluation."""
    controller: str = "original"
    """The OSC setting it trains under (a key of ``CONTROLLER_SETTINGS``): the paper's
    datasets come from the original one; its Door expert appendix has an expert per
    setting."""

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise InputError(f"task must be one of {TASKS}, got {self.task!r}.")
        if self.controller not in CONTROLLER_SETTINGS:
            raise InputError(f"controller must be one of {', '.join(CONTROLLER_SETTINGS)}, "
                             f"got {self.controller!r}.")
        if self.episodes is None:
            object.__setattr__(self, "episodes", TASK_EPISODES[self.task])
        _positive_int("episodes", self.episodes)
        _positive_int("horizon", self.horizon)
        _positive_int("hidden", self.hidden)
        _positive_int("batch_size", self.batch_size)
        _positive_int("warmup_steps", self.warmup_steps, 0)
        _positive_int("eval_every", self.eval_every, 0)
        _positive_int("eval_episodes", self.eval_episodes)
        for name in ("learning_rate", "temperature", "target_update_rate"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)!r}.")
        if not 0 < self.discount <= 1:
            raise InputError(f"discount must lie in (0, 1], got {self.discount!r}.")

    @property
    def total_episodes(self) -> int:
        """``episodes`` as an int (after the task's default is filled in)."""
        return int(self.episodes or 0)

    @property
    def name(self) -> str:
        """The training folder's name: the task, then the controller unless original
        (``"Door"``, ``"Door-modified-stiffness"``)."""
        return run_name(self.task, self.controller)

    def resumable_settings(self) -> dict[str, Any]:
        """Every setting except ``episodes`` (a resumed run must match these); the
        controller only when it is not the original (runs from before it existed)."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if k != "episodes" and not (k == "controller" and v == "original")}


def run_name(task: str, controller: str = "original") -> str:
    """The folder name of ``task``'s expert under ``controller``."""
    return task if controller == "original" else f"{task}-{controller.replace(' ', '-')}"


def sac_config(cfg: SACExpertConfig) -> Any:
    """The ``SACConfig`` of an expert (the paper's SAC settings)."""
    from ohio_opt.rl import NetworkConfig, SACConfig

    return SACConfig(
        batch_size=cfg.batch_size, seed=cfg.seed, normalize_observations=False,
        network=NetworkConfig(hidden_dims=(cfg.hidden, cfg.hidden)),
        actor_learning_rate=cfg.learning_rate, critic_learning_rate=cfg.learning_rate,
        discount=cfg.discount, temperature=cfg.temperature,
        autotune_temperature=not cfg.fixed_temperature,
        temperature_learning_rate=cfg.learning_rate,
        target_update_rate=cfg.target_update_rate, warmup_steps=cfg.warmup_steps,
        replay_capacity=cfg.total_episodes * cfg.horizon, log_interval=10**9,
    )


def _commit() -> dict[str, Any]:
    """The checkout's commit, and whether the files this training runs differ from it."""
    here = Path(__file__).resolve()
    package = here.parents[1].parent / "ohio_opt"
    used = [here, here.parent / "env.py", here.parent / "collect.py", package / "rl"]
    try:
        head = subprocess.run(["git", "-C", str(here.parent), "rev-parse", "HEAD"],
                              check=True, capture_output=True, text=True).stdout.strip()
        changed = subprocess.run(["git", "-C", str(here.parent), "diff", "--quiet", "HEAD",
                                  "--", *map(str, used)], capture_output=True).returncode != 0
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "modified": None}
    return {"commit": head, "modified": changed}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class _Run:
    """The loop's state: the learner's replay (float32), counters, RNG, curve, chunks."""

    def __init__(self, cfg: SACExpertConfig, obs_dim: int, act_dim: int) -> None:
        n = cfg.total_episodes * cfg.horizon
        # One row per transition, [obs | next obs | action | reward], so that a batch is
        # one gather of whole rows (random rows of a large replay miss the cache: one
        # contiguous row costs fewer misses than four scattered pieces); the fields are
        # views of its column blocks.
        self._rows = np.zeros((n, 2 * obs_dim + act_dim + 1), np.float32)
        self._columns = np.cumsum([0, obs_dim, obs_dim, act_dim, 1])
        self.obs, self.next_obs, self.actions, rewards = (
            self._rows[:, a:b] for a, b in zip(self._columns[:-1], self._columns[1:],
                                               strict=True))
        self.rewards = rewards[:, 0]
        self.size = 0
        self.episode = 0
        self.seconds = 0.0
        self.rng = np.random.default_rng(cfg.seed)
        self.curve: list[dict[str, float]] = []
        self.chunks: list[dict[str, Any]] = []
        self.sessions: list[dict[str, Any]] = []
        self.pending: list[dict[str, np.ndarray]] = []  # episodes since the last chunk
        self.metrics: dict[str, Any] = {}  # the last update's (not checkpointed)

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray,
            reward: float) -> None:
        """Append one transition to the learner's replay (cast to float32 in place)."""
        i = self.size
        self.obs[i], self.next_obs[i], self.actions[i], self.rewards[i] = (
            obs, next_obs, action, reward)
        self.size = i + 1

    def sample(self, batch_size: int, terminals: Any) -> dict[str, Any]:
        """``batch_size`` transitions drawn uniformly (this loop's RNG) as tensors; the
        replay holds no terminals (time limits are not terminals): ``terminals`` is the
        zero vector each batch gets a copy of."""
        import torch

        idx = self.rng.integers(0, self.size, batch_size)
        rows = self._rows[idx]  # one gather; the fields are then copied out of the cache
        c = self._columns
        return {"observations": torch.from_numpy(np.ascontiguousarray(rows[:, c[0]:c[1]])),
                "actions": torch.from_numpy(np.ascontiguousarray(rows[:, c[2]:c[3]])),
                "rewards": torch.from_numpy(np.ascontiguousarray(rows[:, c[3]])),
                "next_observations": torch.from_numpy(
                    np.ascontiguousarray(rows[:, c[1]:c[2]])),
                "terminals": terminals.clone()}

    def state(self, env_rng: dict[str, Any]) -> dict[str, Any]:
        return {"size": self.size, "episode": self.episode, "seconds": self.seconds,
                "rng": self.rng.bit_generator.state, "env_rng": env_rng,
                "curve": self.curve, "chunks": self.chunks, "sessions": self.sessions}

    def restore(self, state: dict[str, Any], folder: Path) -> None:
        self.episode, self.seconds = int(state["episode"]), float(state["seconds"])
        self.rng.bit_generator.state = state["rng"]
        self.curve, self.chunks = list(state["curve"]), list(state["chunks"])
        self.sessions = list(state["sessions"])
        k = 0
        for chunk in self.chunks:
            with np.load(folder / "replay" / chunk["file"]) as z:
                m = len(z["rewards"])
                self.obs[k:k + m] = z["observations"]
                self.next_obs[k:k + m] = z["next_observations"]
                self.actions[k:k + m] = z["commands"]
                self.rewards[k:k + m] = z["rewards"]
            k += m
        if k != int(state["size"]):
            raise InputError(f"{folder}: the replay chunks hold {k} transitions, the "
                             f"checkpoint {state['size']}; the folder is damaged.")
        self.size = k


def _write_chunk(folder: Path, run: _Run) -> None:
    if not run.pending:
        return
    first = run.episode - len(run.pending)
    name = f"episodes-{first:05d}-{run.episode:05d}.npz"
    arrays = {k: np.concatenate([ep[k] for ep in run.pending]) for k in REPLAY_FIELDS}
    path = folder / "replay" / name
    with atomic_write(path) as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]
    run.chunks.append({"file": name, "first_episode": first, "end_episode": run.episode,
                       "rows": int(len(arrays["rewards"])), "sha256": _sha256(path)})
    run.pending = []


def _write_curve(path: Path, curve: list[dict[str, float]]) -> None:
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=CURVE_FIELDS)
    w.writeheader()
    w.writerows(curve)
    with atomic_write(path) as fh:
        fh.write(text.getvalue().encode())


def _checkpoint(folder: Path, sac: Any, run: _Run, env: RobosuiteEnv) -> None:
    import torch

    _write_chunk(folder, run)
    loop = json.dumps(run.state(env.robosuite_env.rng.bit_generator.state))
    with atomic_write(folder / _CHECKPOINT) as fh:
        torch.save({"sac": sac.state_dict(), "loop": loop}, fh)
    _write_curve(folder / "curve.csv", run.curve)
    with atomic_write(folder / "replay.json") as fh:
        fh.write(json.dumps({"transitions": run.size, "episodes": run.episode,
                             "chunks": run.chunks}, indent=1).encode())


def read_curve(folder: str | Path) -> list[dict[str, float]]:
    """The learning curve of a training folder (``NaN`` where no evaluation ran)."""
    with (Path(folder) / "curve.csv").open() as f:
        return [{k: float(v) if v != "" else float("nan") for k, v in row.items()}
                for row in csv.DictReader(f)]


def _evaluate(env: RobosuiteEnv, sac: Any, cfg: SACExpertConfig) -> tuple[float, float]:
    """Mean return and success rate of the deterministic policy on the fixed resets."""
    returns, successes = [], []
    for seed in evaluation_seeds(cfg.eval_episodes):
        obs, _ = env.reset(seed=int(seed))
        total, success = 0.0, False
        for _ in range(cfg.horizon):
            a = sac.act(obs.astype(np.float32), deterministic=True)
            obs, r, _, _, info = env.step(np.asarray(a, dtype=np.float64))
            total += r
            success |= info["success"]
        returns.append(total)
        successes.append(success)
    return float(np.mean(returns)), float(np.mean(successes))


def _learner_stats(sac: Any, metrics: dict[str, Any]) -> dict[str, float]:
    """The temperature, and the policy entropy and mean Q of the last update."""
    stats = {"temperature": float(sac.temperature().detach())}
    for key, name in (("entropy", "actor/entropy"), ("q_mean", "critic/q_mean")):
        stats[key] = float(metrics[name]) if name in metrics else float("nan")
    return stats


def _episode(env: RobosuiteEnv, sac: Any, run: _Run, cfg: SACExpertConfig,
             budget: int | None) -> tuple[float, bool] | None:
    """One training episode with one update per step; ``None`` if ``budget`` ran out."""
    import torch

    seed = TRAIN_SEED_STREAM * SEED_STRIDE + run.episode
    obs, info = env.reset(seed=seed)
    h = cfg.horizon
    rec = {"observations": np.zeros((h, obs.size)), "next_observations": np.zeros((h, obs.size)),
           "commands": np.zeros((h, run.actions.shape[1])), "rewards": np.zeros(h),
           "actions": np.zeros((h, env.substeps * 7)),
           "substep_states": np.zeros((h, env.substeps, 18)),
           "initial_joints": np.repeat(info["initial_joints"][None], h, axis=0),
           "success": np.zeros(h, np.int8)}
    terminals = torch.zeros(cfg.batch_size)
    start = run.size
    act_dim, first_update = run.actions.shape[1], max(cfg.warmup_steps, cfg.batch_size)
    observations, next_observations = rec["observations"], rec["next_observations"]
    commands, rewards, success = rec["commands"], rec["rewards"], rec["success"]
    states = rec["substep_states"]
    torques = rec["actions"].reshape(h, env.substeps, 7)  # a view: (substep, joint) rows
    for t in range(h):
        if budget is not None and t >= budget:
            run.size = start  # abandoned: as if the process had been killed here
            return None
        o32 = obs.astype(np.float32)
        if run.size < cfg.warmup_steps:
            a32 = np.asarray(run.rng.uniform(-1.0, 1.0, act_dim), dtype=np.float32)
        else:
            a32 = sac.act(o32, deterministic=False)  # float32 (act_dim,)
        command = a32.astype(np.float64)
        nxt, reward, _, _, step = env.step(command)
        observations[t], next_observations[t] = obs, nxt
        commands[t], rewards[t] = command, reward
        torques[t], states[t] = step["torques"], step["substep_states"]
        success[t] = step["success"]
        run.add(o32, nxt, a32, reward)
        obs = nxt
        if run.size >= first_update:
            run.metrics = sac.update_sampled(run.sample(cfg.batch_size, terminals))
    run.pending.append(rec)
    return float(rec["rewards"].sum()), bool(rec["success"].any())


def _open(cfg: SACExpertConfig, folder: Path) -> tuple[Any, _Run, RobosuiteEnv]:
    """The env, the SAC agent and the loop state, fresh or from ``folder``'s checkpoint."""
    import torch

    from ohio_opt.rl import SAC

    env = RobosuiteEnv(cfg.task, CONTROLLER_SETTINGS[cfg.controller], horizon=cfg.horizon,
                       seed=cfg.seed)
    obs_dim, act_dim = (int(np.prod(space.shape or ()))
                        for space in (env.observation_space, env.action_space))
    sac = SAC(sac_config(cfg), (obs_dim,), (act_dim,))
    run = _Run(cfg, obs_dim, act_dim)
    settings = folder / "settings.json"
    if settings.exists():
        saved = json.loads(settings.read_text())
        if saved != cfg.resumable_settings():
            raise InputError(
                f"{folder} holds a run with settings {saved}; resume it with those settings "
                "(only episodes may change) or pass another directory.")
    if (folder / _CHECKPOINT).exists():
        state = torch.load(folder / _CHECKPOINT, map_location="cpu", weights_only=True)
        loop = json.loads(state["loop"])
        if int(loop["episode"]) > cfg.total_episodes:
            raise InputError(
                f"{folder} already holds {loop['episode']} episodes; pass episodes of at least "
                "that to resume it (that many ends it there).")
        sac.load_state_dict(state["sac"])
        run.restore(loop, folder)
        listed = {c["file"] for c in run.chunks}
        for orphan in (folder / "replay").glob("*.npz"):  # written after the checkpoint
            if orphan.name not in listed:
                orphan.unlink()
        env.robosuite_env.rng.bit_generator.state = loop["env_rng"]
        log.info("resumed %s at episode %d (%d transitions)", folder, run.episode, run.size)
    else:
        with atomic_write(settings) as fh:
            fh.write(json.dumps(cfg.resumable_settings(), indent=1).encode())
    return sac, run, env


def train_sac_expert(
    cfg: SACExpertConfig,
    directory: str | Path | None = None,
    *,
    checkpoint_minutes: float = 5.0,
    max_minutes: float | None = None,
    stop_after_steps: int | None = None,
) -> Path:
    """Train (or resume) one expert; returns its folder ``<directory>/<cfg.name>``.

    Parameters
    ----------
    cfg : SACExpertConfig
    directory : path, optional
        Parent of the run's folder (default :func:`default_directory`).
    checkpoint_minutes : float
        Wall time between checkpoints (at the first episode boundary past it; 0: after
        every episode).
    max_minutes : float, optional
        Stop, checkpointed, at the first episode boundary past this wall time (this call's);
        run again to continue.
    stop_after_steps : int, optional
        Abandon the run after this many environment steps of this call, writing nothing
        for the unfinished episode or since the last checkpoint, as a killed process would
        (to test resumption).
    """
    import torch

    if checkpoint_minutes < 0:
        raise InputError(f"checkpoint_minutes must be >= 0, got {checkpoint_minutes!r}.")
    if stop_after_steps is not None:
        _positive_int("stop_after_steps", stop_after_steps, 0)
    folder = Path(directory or default_directory()) / cfg.name
    folder.mkdir(parents=True, exist_ok=True)
    sac, run, env = _open(cfg, folder)
    run.sessions.append({**_commit(), "from_episode": run.episode,
                         "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                         "torch_threads": torch.get_num_threads()})
    # The env, the networks and the replay live as long as the run: frozen, the garbage
    # collector's periodic full passes no longer walk them (about 0.2 ms per step before).
    gc.freeze()
    try:
        return _train(env, sac, run, cfg, folder, checkpoint_minutes, max_minutes,
                      stop_after_steps)
    finally:
        gc.unfreeze()


def _train(env: RobosuiteEnv, sac: Any, run: _Run, cfg: SACExpertConfig, folder: Path,
           checkpoint_minutes: float, max_minutes: float | None,
           stop_after_steps: int | None) -> Path:
    """:func:`train_sac_expert`'s episodes, evaluations and checkpoints."""
    t0 = last = time.perf_counter()
    base, steps = run.seconds, 0
    finished = run.episode >= cfg.total_episodes
    while run.episode < cfg.total_episodes:
        budget = None if stop_after_steps is None else stop_after_steps - steps
        result = _episode(env, sac, run, cfg, budget)
        if result is None:
            env.close()
            return folder
        steps += cfg.horizon
        ret, success = result
        run.episode += 1
        run.seconds = base + time.perf_counter() - t0
        ev_ret, ev_succ = float("nan"), float("nan")
        if cfg.eval_every and (run.episode % cfg.eval_every == 0
                               or run.episode == cfg.total_episodes):
            ev_ret, ev_succ = _evaluate(env, sac, cfg)
        run.curve.append({"episode": run.episode, "env_steps": run.size,
                          "updates": sac.total_updates, "seconds": round(run.seconds, 1),
                          "return": ret, "success": float(success), "eval_return": ev_ret,
                          "eval_success": ev_succ, **_learner_stats(sac, run.metrics)})
        log.info("%s episode %d: return %.1f success %d eval %.1f (%.2f) %.0f s", cfg.task,
                 run.episode, ret, success, ev_ret, ev_succ, run.seconds)
        now = time.perf_counter()
        out_of_time = max_minutes is not None and now - t0 > 60 * max_minutes
        finished = run.episode == cfg.total_episodes
        if finished or out_of_time or now - last >= 60 * checkpoint_minutes:
            _checkpoint(folder, sac, run, env)
            last = now
        if out_of_time:
            break
    if finished and not (folder / "expert.pt").exists():
        sac.save(folder / "expert.pt")
    env.close()
    return folder


def replay_trajectories(folder: str | Path) -> Trajectories:
    """The checkpointed replay buffer of a training folder as ``Trajectories``.

    The fields are :func:`~ohio_opt.problems.robosuite.collect.collect`'s: ``actions`` the
    applied torques ``(N, 35)``, ``commands`` the SAC commands, ``substep_states``,
    ``initial_joints``, ``success``, ``episode``; ``terminals`` all false, ``timeouts`` at
    each episode's last step. Episodes after the last checkpoint are not included.
    """
    import torch

    folder = Path(folder)
    if not (folder / _CHECKPOINT).exists():
        raise InputError(f"{folder} holds no checkpoint; train with train_sac_expert first.")
    state = torch.load(folder / _CHECKPOINT, map_location="cpu", weights_only=True)
    loop = json.loads(state["loop"])
    settings = json.loads((folder / "settings.json").read_text())
    parts: dict[str, list[np.ndarray]] = {k: [] for k in REPLAY_FIELDS}
    for chunk in loop["chunks"]:
        with np.load(folder / "replay" / chunk["file"]) as z:
            for k in REPLAY_FIELDS:
                parts[k].append(z[k])
    if not loop["chunks"]:
        raise InputError(f"{folder}'s checkpoint holds no finished episode yet.")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    h, n = int(settings["horizon"]), len(arrays["rewards"])
    timeouts = np.zeros(n, dtype=bool)
    timeouts[h - 1 :: h] = True
    controller = settings.get("controller", "original")
    gains = CONTROLLER_SETTINGS[controller]
    return Trajectories(
        **arrays,
        terminals=np.zeros(n, dtype=bool),
        timeouts=timeouts,
        episode=np.repeat(np.arange(n // h), h),
        metadata={
            "domain": f"robosuite/{settings['task']}",
            "controller": {"type": "OSC_POSE", **gains.as_config(),
                           "substeps": int(arrays["substep_states"].shape[1])},
            "source": "online SAC replay buffer",
            "controller_setting": controller,
            "seed": int(settings["seed"]),
            "episodes": n // h,
            "steps": h,
        },
    )


def replay_checksums(folder: str | Path) -> dict[str, Any]:
    """sha256 of each replay field over all checkpointed transitions in row order.

    Independent of how the run was split into chunks (wall-clock checkpoints); the chunk
    files' own sha256 are in ``replay.json``.
    """
    traj = replay_trajectories(folder)
    fields: dict[str, str] = {}
    for k in REPLAY_FIELDS:
        a = np.ascontiguousarray(getattr(traj, k))
        fields[k] = hashlib.sha256(a.tobytes()).hexdigest()
    return {"transitions": int(len(traj.rewards)), "episodes": int(traj.metadata["episodes"]),
            "fields": fields,
            "dtypes": {k: str(np.asarray(getattr(traj, k)).dtype) for k in REPLAY_FIELDS}}


def load_expert(path: str | Path) -> Any:
    """A SAC agent from ``expert.pt``, ``actor.pt`` (exported) or ``checkpoint.pt``."""
    import torch

    from ohio_opt.rl import SAC, SACConfig

    path = Path(path)
    if not path.exists():
        raise InputError(f"no such file {path}.")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if "loop" in state:  # a training checkpoint
        state = state["sac"]
    sac = SAC(SACConfig(**state["config"]), tuple(state["observation_shape"]),
              tuple(state["action_shape"]))
    if "actor_only" in state:
        sac.actor.load_state_dict(state["actor"])
    else:
        sac.load_state_dict(state)
    return sac


def export_results(folder: str | Path, out: str | Path) -> Path:
    """Copy a run's learning curve, replay checksums and (finished) actor into ``out/task``.

    Writes ``curve.csv``, ``replay_checksums.json``, ``run.json`` (settings, sessions with
    their commits, progress, wall time) and, once ``expert.pt`` exists, ``actor.pt`` (the
    policy's weights and config, loadable with :func:`load_expert`).
    """
    import torch

    folder = Path(folder)
    settings = json.loads((folder / "settings.json").read_text())
    target = Path(out) / run_name(settings["task"], settings.get("controller", "original"))
    target.mkdir(parents=True, exist_ok=True)
    state = torch.load(folder / _CHECKPOINT, map_location="cpu", weights_only=True)
    loop = json.loads(state["loop"])
    _write_curve(target / "curve.csv", loop["curve"])
    with atomic_write(target / "replay_checksums.json") as fh:
        fh.write(json.dumps(replay_checksums(folder), indent=1).encode())
    info = {"settings": settings, "episodes_done": loop["episode"],
            "transitions": loop["size"], "seconds": loop["seconds"],
            "sessions": loop["sessions"], "finished": (folder / "expert.pt").exists()}
    with atomic_write(target / "run.json") as fh:
        fh.write(json.dumps(info, indent=1).encode())
    if (folder / "expert.pt").exists():
        full = torch.load(folder / "expert.pt", map_location="cpu", weights_only=True)
        with atomic_write(target / "actor.pt") as fh:
            torch.save({"actor_only": True, "config": full["config"],
                        "observation_shape": full["observation_shape"],
                        "action_shape": full["action_shape"],
                        "actor": full["modules"]["actor"]}, fh)
    return target


def measure_throughput(task: str = "Lift", steps: int = 2000, *, seed: int = 0,
                       hidden: int = 256, batch_size: int = 100) -> dict[str, Any]:
    """Steps per second of training (env step, policy sample, one update) on this thread.

    Times ``steps`` environment steps with random commands alone, then ``steps`` training
    steps (policy sample, environment step, one update of the paper's size; the replay
    starts with one batch of stand-in transitions so that every step updates; episodes of
    :data:`HORIZON` steps), and projects the task's paper-length run from the latter.
    """
    import torch

    _positive_int("steps", steps)
    cfg = SACExpertConfig(task=task, seed=seed, hidden=hidden, batch_size=batch_size,
                          episodes=-(-(steps + batch_size) // HORIZON), warmup_steps=0,
                          eval_every=0)
    sac, run, env = _open(cfg, Path(_scratch()))
    rng = np.random.default_rng(seed)
    env.reset(seed=0)
    for _ in range(cfg.horizon):  # robosuite's first steps are slow (lazy set-up): untimed
        env.step(rng.uniform(-1, 1, 7))
    env.reset(seed=0)
    t = time.perf_counter()
    for i in range(steps):
        if i and i % cfg.horizon == 0:
            env.reset(seed=i)
        env.step(rng.uniform(-1, 1, 7))
    env_rate = steps / (time.perf_counter() - t)
    # One batch of stand-in transitions, so that every timed step samples and updates.
    run.obs[:batch_size] = rng.normal(size=run.obs[:batch_size].shape)
    run.next_obs[:batch_size] = rng.normal(size=run.obs[:batch_size].shape)
    run.actions[:batch_size] = rng.uniform(-1, 1, run.actions[:batch_size].shape)
    run.size = batch_size
    t = time.perf_counter()
    remaining = steps
    while remaining > 0:
        n = min(cfg.horizon, remaining)
        _episode(env, sac, run, cfg, n if n < cfg.horizon else None)
        remaining -= n
        run.episode += 1
    train_rate = steps / (time.perf_counter() - t)
    env.close()
    total = TASK_EPISODES[task] * HORIZON
    return {"task": task, "steps": steps, "torch_threads": torch.get_num_threads(),
            "env_steps_per_s": env_rate, "train_steps_per_s": train_rate,
            "projected_hours": total / train_rate / 3600, "total_steps": total}


def _scratch() -> str:
    import tempfile

    return tempfile.mkdtemp(prefix="sac_throughput_")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=TASKS, required=True)
    parser.add_argument("--episodes", type=int, default=None,
                        help="training episodes (default: Lift 2000, Door 1500)")
    parser.add_argument("--dir", type=Path, default=None,
                        help="parent folder (default cache_root()/robosuite_sac)")
    parser.add_argument("--controller", choices=tuple(CONTROLLER_SETTINGS), default="original",
                        help="the OSC setting to train under (default: original)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint-minutes", type=float, default=5.0)
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="stop (checkpointed) after this wall time; rerun to continue")
    parser.add_argument("--eval-every", type=int, default=20,
                        help="episodes between deterministic evaluations (0: none)")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--fixed-temperature", action="store_true",
                        help="keep the entropy temperature at 0.3 (the paper's statement; "
                        "it leaves the Lift policy uniform) instead of tuning it")
    parser.add_argument("--results", type=Path, default=None,
                        help="export curve, checksums and actor here when the run ends")
    parser.add_argument("--export", type=Path, default=None, metavar="DIR",
                        help="only export the run's current state to DIR/<run> and exit")
    parser.add_argument("--measure", type=int, default=None, metavar="STEPS",
                        help="only measure training steps/s over STEPS steps and exit")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.measure is not None:
        log.info("%s", json.dumps(measure_throughput(args.task, args.measure, seed=args.seed)))
        return
    folder = Path(args.dir or default_directory()) / run_name(args.task, args.controller)
    if args.export is not None:
        log.info("exported to %s", export_results(folder, args.export))
        return
    cfg = SACExpertConfig(task=args.task, episodes=args.episodes, seed=args.seed,
                          eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                          fixed_temperature=args.fixed_temperature, controller=args.controller)
    train_sac_expert(cfg, args.dir, checkpoint_minutes=args.checkpoint_minutes,
                     max_minutes=args.max_minutes)
    if args.results is not None:
        log.info("exported to %s", export_results(folder, args.results))


if __name__ == "__main__":
    main()
