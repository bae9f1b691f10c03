"""The paper's Tables 2 and 3 on robosuite Lift and Door: data, relabelling, IQL, deployment.

``DOMAIN`` is the table on the experiment runner (``ohio run robosuite --preset P``,
``ohio results table robosuite --preset P``): rows are the controller deployed (and Table
3's ``"Door reduced data"``), columns ``"<task> <learner>"``, one cell per seed; see
:class:`RobosuiteDomain`. Tables 2 and 3 are one grid: Table 2 is the IQL and OHIO columns
under the three controllers, Table 3 the original controller's row of OHIO, Observed State,
HRL-joint and HRL-reduced, and the reduced-data row. Per task:

1. **Data** (``TableConfig.data``). ``"sac"`` (the paper's): every transition of the
   replay buffer of the task's online SAC expert trained under the original OSC
   (:mod:`.sac_experts`: Lift 2,000 episodes, Door 1,500, horizon 500), read from its
   finished training folder (``TableConfig.sac_directory``, default
   :func:`.sac_experts.default_directory`). ``"scripted"`` (a named option, the
   ``reduced`` and ``quick`` presets'): the task's scripted expert (:mod:`.experts`) under
   the original OSC, the same number of episodes at every exploration-noise level of
   ``TableConfig.noise_levels`` (expert … poor), concatenated into one ``Trajectories``
   (torques as actions, the sent commands, substep states and initial joints as fields).
2. **Targets** per column: ``"IQL"`` the raw commands the behaviour policy sent (the
   paper's IQL on raw actions, the same for every deployed controller); ``"OHIO"`` the
   commands recovered by :func:`~.inverses.relabel_osc` with the inverse of the
   controller *deployed* in that row (the goals that reproduce the logged torques under
   the original, modified-stiffness or modified-damping OSC); ``"Observed State"`` the
   command toward the observed next pose (:func:`~.inverses.observed_state_goals`),
   deployed under the original controller only (Table 3's column); ``"HRL-joint"`` /
   ``"HRL-reduced"`` the hindsight goals of :mod:`.hrl` (the arm joints, or the
   end-effector pose only, one control step ahead), deployed through a low level learned
   from the logged torques instead of the OSC, under the original controller only. The
   gripper command is logged and appended unchanged (the OSC does not drive it). OHIO's
   inverse (``TableConfig.relabel_starts``): ``"multi"`` our Gauss-Newton with its
   multi-start and random restarts where the first start leaves a window unfitted;
   ``"single"`` one start per window (zero command), as the research code's gradient
   descent, about eight times cheaper on windows no goal fits (under the modified gains
   none of the five substeps' torques are reproduced exactly).
3. **IQL** (``ohio_opt.rl.IQL``, ``TableConfig.iql``, :data:`IQL_CHOICES`) on each target
   set: ``"paper"`` the appendix's settings (learning rate 1e-3 for actor and critics,
   γ 0.97, temperature 3 / 1 and expectile 0.7 / 0.9 for Lift / Door); ``"research"`` the
   research code's (actor 1e-4, critics 3e-4, γ 0.99, temperature 3 / 0.1, expectile
   0.7 / 0.9, advantage weights clipped at 100); ``"research-loop"`` the research code's
   with two choices of its training loop (batches of 100, the value target and
   advantages read at the next state); batch 256 and τ 0.005 otherwise. One
   policy per (task, column, controller the targets are made for, seed). ``IQL`` and
   ``Observed State`` targets do not depend on the deployed controller, so one policy per
   seed serves every row.
4. **Deployment** through ``ohio_opt.evaluate`` with a
   :class:`~ohio_opt.agent.HierarchicalAgent`: one goal (the 6-D pose command and the
   gripper) per control step, decoded from the policy's ``[-1, 1]`` outputs; the low
   level is robosuite's own OSC with the row's gains, which turns the goal into torques at
   each of the step's 5 substeps inside ``env.step`` (:class:`EnvOSC` hands the goal to it);
   for the HRL columns the low level is the learned one, its torques applied through
   robosuite's ``JOINT_TORQUE`` controller (:func:`.hrl.deploy_hrl`).
5. **Reduced data** (row ``"Door reduced data"``, OHIO and HRL-joint): the first
   ``TableConfig.reduced_episodes_per_level`` of every ``episodes_per_level``
   consecutive episodes of the Door dataset (scripted data: of every noise level; SAC
   data: of every block of training, so every stage of training is kept; 2 of 5, 40 % of
   the transitions, in both presets), deployed under the original controller. The paper
   does not say how it reduced its data.

Scores are ``100 × return / reference``, mean over seeds ± std over the seeds' means. The
reference is the behaviour expert's mean return under the original controller on the same
evaluation resets (every seed's): with SAC data the online SAC agent's deterministic policy
(the paper's "online RL performance"), with scripted data the noise-free scripted expert.
That expert's own score under every controller setting is a column too
(``"<task> expert"``).

Every IQL cell records its validation curve: the deployed policy's mean return on
``validation_episodes`` resets from :func:`validation_seed` (never the evaluation resets,
nor the data's) before training and every ``iql_steps / validation_points`` updates (raw
returns; steps in updates; ``convergence.VALIDATION_POINTS`` points, the quick preset's 2,
too few to judge), under the cell's controller for OHIO and the HRL columns and under the
original one for the IQL and Observed State policies, whose training does not
depend on the deployed controller (one policy, one curve, shared by the rows). The
record's ``converged`` is judged from it; the expert cells train nothing (``learner``
False).
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt import Trajectories
from ohio_opt._validation import positive_int
from ohio_opt.agent import HierarchicalAgent
from ohio_opt.errors import InputError
from ohio_opt.evaluate import evaluate
from ohio_opt.experiments import (
    Cell,
    CellContext,
    CellOutcome,
    ClaimCheck,
    Domain,
    Preset,
    ResultTable,
)
from ohio_opt.experiments.claims import (
    Figure,
    Figures,
    Verdict,
    above,
    all_of,
    below,
    check,
    collapses,
    keeps_level,
    near,
    works,
)
from ohio_opt.experiments.convergence import VALIDATION_POINTS, validation_interval
from ohio_opt.models.osc import OSCGains
from ohio_opt.problems.paper import TABLE2, TABLE3

from .collect import SEED_STRIDE, collect, episode_success
from .env import CONTROLLER_SETTINGS, HORIZON, TASKS, RobosuiteEnv
from .experts import NOISE_LEVELS, make_expert
from .hrl import deploy_hrl, hrl_targets, track_episode, train_low_level
from .inverses import observed_state_goals, osc_inverse, relabel_osc

__all__ = [
    "check_positive_fields",
    "SETTINGS",
    "REDUCED_DATA",
    "ROWS",
    "COLUMNS",
    "HRL_GOALS",
    "TABLE_COLUMNS",
    "IQL_SETTINGS",
    "EVAL_SEED",
    "VALIDATION_SEED",
    "PRESETS",
    "PAPER_TABLE",
    "TableConfig",
    "config_of",
    "EnvOSC",
    "collect_dataset",
    "sac_dataset",
    "sac_reference",
    "IQL_CHOICES",
    "DATA_SOURCES",
    "RELABEL_STARTS",
    "concatenate",
    "reduced_dataset",
    "training_targets",
    "train_iql",
    "deploy",
    "expert_reference",
    "eval_seed",
    "validation_seed",
    "RobosuiteDomain",
    "robosuite_claims",
    "table3_markdown",
    "DOMAIN",
]

log = logging.getLogger(__name__)

#: Controller settings at deployment (the rows of Table 2).
SETTINGS = tuple(CONTROLLER_SETTINGS)
#: Table 3's reduced-data row (Door, under the original controller).
REDUCED_DATA = "Door reduced data"
#: The table's rows: the deployed controllers, then the reduced-data row.
ROWS = (*SETTINGS, REDUCED_DATA)
#: Learners (the columns): IQL on raw commands, OHIO, Observed State, the HRL baselines.
COLUMNS = ("IQL", "OHIO", "Observed State", "HRL-joint", "HRL-reduced")
#: The HRL columns' goal spaces (:data:`.hrl.GOAL_KINDS`).
HRL_GOALS = {"HRL-joint": "joint", "HRL-reduced": "reduced"}
#: The paper's IQL settings per task (temperature, expectile); the rest in :func:`train_iql`.
IQL_SETTINGS: dict[str, dict[str, Any]] = {"Lift": {"temperature": 3.0, "expectile": 0.7},
                "Door": {"temperature": 1.0, "expectile": 0.9}}
#: ``TableConfig.iql``: the ``IQLConfig`` fields per choice and task (batch 256, τ 0.005
#: in both). "paper": the appendix's; "research": the research code's.
IQL_CHOICES: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {task: {"discount": 0.97, "actor_learning_rate": 1e-3,
                     "critic_learning_rate": 1e-3, **IQL_SETTINGS[task]} for task in TASKS},
    "research": {task: {"discount": 0.99, "actor_learning_rate": 1e-4,
                        "critic_learning_rate": 3e-4, "max_weight": 100.0,
                        "temperature": {"Lift": 3.0, "Door": 0.1}[task],
                        "expectile": IQL_SETTINGS[task]["expectile"]} for task in TASKS},
}
#: ``"research-loop"``: ``"research"`` with two choices of the research code's training
#: loop (``main_IQL.py``): batches of 100 and the value target and advantages read at the
#: next state (``IQLConfig.value_target="next_state"``). Its per-critic gradient clip at
#: 1 and 1M updates are not (the budget's ``iql_steps`` sets the updates).
IQL_CHOICES["research-loop"] = {task: {**IQL_CHOICES["research"][task], "batch_size": 100,
                                       "value_target": "next_state"} for task in TASKS}
#: ``TableConfig.data``: the online SAC experts' replay buffers, or the scripted experts.
DATA_SOURCES = ("sac", "scripted")
#: ``TableConfig.relabel_starts``: our multi-start inverse, or one start per window.
RELABEL_STARTS = ("multi", "single")
#: Evaluation resets start here (the datasets use seed streams ``data_seed * SEED_STRIDE``
#: onward with small ``data_seed``, far below).
EVAL_SEED = 900_000_000
#: Validation resets (the curves of training) start here, below the evaluation's.
VALIDATION_SEED = 800_000_000


def check_positive_fields(config: Any, names: Sequence[str]) -> None:
    """Refuse a size setting of ``config`` (by attribute name) that is not an integer ≥ 1."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InputError(f"{name} must be a positive integer, got {value!r}.")


@dataclass(frozen=True)
class TableConfig:
    """Sizes of the data, IQL and evaluation behind Tables 2 and 3 (from a preset)."""

    noise_levels: tuple[float, ...] = NOISE_LEVELS
    """Exploration-noise levels of the behaviour data, one block of episodes each."""
    episodes_per_level: int = 5
    """Episodes of the scripted expert at each noise level."""
    horizon: int = HORIZON
    """Control steps per episode, in the data and at evaluation."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """IQL seeds; each seed is evaluated on its own resets."""
    iql_steps: int = 2_000
    """IQL gradient updates per policy."""
    eval_episodes: int = 4
    """Evaluation episodes per (policy seed, controller setting)."""
    data_seed: int = 0
    """Seed stream of the datasets (level ``i`` uses stream ``data_seed * 16 + i``)."""
    threads: int = 1
    """Threads of the relabelling's batched evaluation."""
    iql_overrides: dict[str, Any] = field(default_factory=dict)
    """Extra ``IQLConfig`` fields (e.g. ``{"network": {"hidden_dims": (64, 64)}}``)."""
    low_level_steps: int = 5_000
    """Minibatch updates of the HRL columns' learned low level."""
    reduced_episodes_per_level: int = 2
    """Episodes per noise level kept in the reduced-data row."""
    hidden: int = 256
    """Hidden units of the learned low level's two layers."""
    validation_episodes: int = 1
    """Validation episodes per point of a learner's validation curve."""
    validation_points: int = VALIDATION_POINTS
    """Validations after the untrained one (``iql_steps / validation_points`` apart)."""
    data: str = "scripted"
    """Behaviour data, one of :data:`DATA_SOURCES` (module docstring, step 1)."""
    sac_directory: str | None = None
    """With ``data="sac"``: the parent of the SAC experts' training folders (``<task>/``);
    None for :func:`.sac_experts.default_directory`."""
    iql: str = "paper"
    """IQL settings, a key of :data:`IQL_CHOICES`."""
    relabel_starts: str = "multi"
    """OHIO's inverse, one of :data:`RELABEL_STARTS` (module docstring, step 2)."""

    def __post_init__(self) -> None:
        check_positive_fields(self, ("episodes_per_level", "horizon", "iql_steps",
                                     "eval_episodes", "threads", "low_level_steps",
                                     "reduced_episodes_per_level", "hidden",
                                     "validation_episodes", "validation_points"))
        if not self.seeds or not self.noise_levels:
            raise InputError("seeds and noise_levels must be non-empty.")
        if any(not np.isfinite(n) or n < 0 for n in self.noise_levels):
            raise InputError(f"noise_levels must be non-negative, got {self.noise_levels}.")
        if self.horizon > HORIZON:
            raise InputError(f"horizon must be at most {HORIZON}, got {self.horizon}.")
        for name, value, allowed in (("data", self.data, DATA_SOURCES),
                                     ("iql", self.iql, tuple(IQL_CHOICES)),
                                     ("relabel_starts", self.relabel_starts, RELABEL_STARTS)):
            if value not in allowed:
                raise InputError(f"{name} must be one of {', '.join(allowed)}; got {value!r}.")
        if self.reduced_episodes_per_level > self.episodes_per_level:
            raise InputError(
                f"reduced_episodes_per_level ({self.reduced_episodes_per_level}) must not "
                f"exceed episodes_per_level ({self.episodes_per_level}).")


class EnvOSC:
    """The low level of the deployed agent: robosuite's OSC inside ``env.step``.

    ``RobosuiteEnv``'s action *is* the OSC's goal (6-D pose command in robosuite's units
    and the gripper command): robosuite runs the OSC with the environment's gains at every
    physics substep, so this low-level policy hands the goal on unchanged (clipped to the
    command range) and the torques come from the controller deployed in that row.
    """

    def __call__(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(goal, dtype=float), -1.0, 1.0)


def concatenate(parts: list[Trajectories], metadata: dict[str, Any]) -> Trajectories:
    """One ``Trajectories`` of ``parts`` in order (field ``episode`` renumbered)."""
    if not parts:
        raise InputError("nothing to concatenate: give at least one Trajectories.")
    names = parts[0].fields
    if any(p.fields != names for p in parts):
        raise InputError("the Trajectories to concatenate must have the same fields.")
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in names}
    offsets = np.cumsum([0] + [int(p.episode.max()) + 1 for p in parts[:-1]])
    arrays["episode"] = np.concatenate([p.episode + o for p, o in zip(parts, offsets,
                                                                      strict=True)])
    return Trajectories(**arrays, metadata=metadata)


def reduced_dataset(traj: Trajectories, keep: int, block: int | None = None) -> Trajectories:
    """The first ``keep`` of every ``block`` consecutive episodes of ``traj``.

    ``block`` defaults to a :func:`collect_dataset` set's episodes per noise level (the
    first ``keep`` episodes of every level); for SAC data pass it (every stage of
    training kept).
    """
    scripted = block is None
    if block is None:
        if "episodes_per_level" not in traj.metadata:
            raise InputError("the trajectories' metadata name no episodes_per_level (they are "
                             "not a collect_dataset set): pass block=, the episodes per block.")
        per = int(traj.metadata["episodes_per_level"])
    else:
        per = positive_int(block, "block", hint=" (episodes per block)")
    positive_int(keep, "keep")
    if keep > per:
        raise InputError(f"keep must be an integer in [1, {per}], got {keep!r}.")
    mask = traj.episode % per < keep
    arrays = {k: traj[k][mask] for k in traj.fields}
    _, arrays["episode"] = np.unique(arrays["episode"], return_inverse=True)
    if scripted:
        success = episode_success(traj).reshape(-1, per)[:, :keep].mean(axis=1)
        extra: dict[str, Any] = {"episodes_per_level": keep,
                                 "success_per_level": success.tolist()}
    else:
        kept = episode_success(traj)[np.arange(int(traj.episode.max()) + 1) % per < keep]
        extra = {"kept_per_block": keep, "block": per, "success": float(kept.mean())}
    return Trajectories(**arrays, metadata={**traj.metadata, **extra, "reduced_from": per})


def collect_dataset(task: str, cfg: TableConfig) -> Trajectories:
    """The task's behaviour data: ``cfg.episodes_per_level`` episodes per noise level."""
    env = RobosuiteEnv(task, seed=cfg.data_seed, horizon=cfg.horizon)
    parts = [collect(env, cfg.episodes_per_level, noise=level, seed=cfg.data_seed * 16 + i)
             for i, level in enumerate(cfg.noise_levels)]
    env.close()
    success = [float(episode_success(p).mean()) for p in parts]
    traj = concatenate(parts, {**parts[0].metadata, "noise_levels": list(cfg.noise_levels),
                               "episodes_per_level": cfg.episodes_per_level,
                               "success_per_level": success})
    log.info("%s data: %d transitions, success per level %s", task, len(traj), success)
    return traj


def sac_dataset(task: str, cfg: TableConfig) -> Trajectories:
    """Every transition of ``task``'s finished online SAC run (``cfg.sac_directory``).

    The metadata add ``replay_sha256`` (of the run's ``replay.json``, which lists every
    replay chunk's sha256).
    """
    from .sac_experts import default_directory, replay_trajectories

    folder = Path(cfg.sac_directory or default_directory()) / task
    if not (folder / "expert.pt").exists():
        raise InputError(
            f"{folder} holds no finished SAC expert (expert.pt); train it first with "
            f"`python -m ohio_opt.problems.robosuite.sac_experts --task {task}` (hours on one "
            "core; the same command resumes it), or choose the scripted data (data='scripted').")
    traj = replay_trajectories(folder)
    if int(traj.metadata["steps"]) != cfg.horizon:
        raise InputError(f"{folder}'s episodes have {traj.metadata['steps']} steps; the table "
                         f"needs horizon {cfg.horizon}.")
    traj.metadata["replay_sha256"] = _replay_digest(task, cfg)
    log.info("%s SAC data: %d transitions (%d episodes)", task, len(traj),
             traj.metadata["episodes"])
    return traj


def training_targets(traj: Trajectories, column: str, gains: OSCGains | None = None, *,
                     threads: int = 1, starts: str = "multi",
                     checkpoint: Path | None = None) -> dict[str, np.ndarray]:
    """The offline-RL transitions of ``column``: actions in ``[-1, 1]`` (7: pose, gripper).

    ``gains`` (OHIO only) is the controller the goals are recovered for, ``starts`` the
    inverse's (:data:`RELABEL_STARTS`) and ``checkpoint`` a folder where its relabelling
    keeps completed chunks (an interrupted relabelling resumes there).
    """
    if column not in ("IQL", "OHIO", "Observed State"):
        raise InputError(f"column must be one of IQL, OHIO, Observed State, got {column!r} "
                         "(the HRL columns' targets are hrl.hrl_targets).")
    base = {k: traj[k] for k in ("observations", "rewards", "next_observations",
                                 "terminals", "timeouts")}
    gripper = traj.commands[:, 6:7]
    if column == "IQL":
        return {**base, "actions": np.clip(traj.commands, -1.0, 1.0)}
    if column == "Observed State":
        return {**base, "actions": np.hstack([observed_state_goals(traj), gripper])}
    if starts not in RELABEL_STARTS:
        raise InputError(f"starts must be one of {', '.join(RELABEL_STARTS)}; got {starts!r}.")
    gains = gains or CONTROLLER_SETTINGS["original"]
    options: dict[str, Any] = {} if starts == "multi" else {"multistart": "off",
                                                            "restarts": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        ds = relabel_osc(traj, osc_inverse(gains, **options), progress=False,
                         threads=threads, checkpoint=checkpoint)
    rows = ds.start_index
    return {"observations": ds.observations, "rewards": ds.rewards,
            "next_observations": ds.next_observations, "terminals": ds.terminals,
            "timeouts": ds.timeouts,
            "actions": np.hstack([ds.goals, gripper[rows]]),
            "residual": np.asarray(ds.residual)}


def train_iql(data: dict[str, np.ndarray], task: str, seed: int, steps: int,
              overrides: dict[str, Any] | None = None, checkpoint: Path | None = None,
              validate: Callable[[Any], float] | None = None,
              validation_points: int = VALIDATION_POINTS, settings: str = "paper") -> Any:
    """IQL with ``settings`` (:data:`IQL_CHOICES`) on ``data`` (actions in ``[-1, 1]``).

    With ``checkpoint`` training is checkpointed there and resumes from it. ``validate(agent)
    -> float`` is scored before training and every ``steps / validation_points`` updates
    (``fit``'s; the curve in ``agent.validation_curve``, kept in its checkpoints).
    """
    from ohio_opt.rl import IQL, IQLConfig

    if settings not in IQL_CHOICES:
        raise InputError(f"settings must be one of {', '.join(IQL_CHOICES)}; got {settings!r}.")
    config = IQLConfig(**{"batch_size": 256, "target_update_rate": 0.005, "seed": seed,
                          "log_interval": max(1, min(1000, steps)),
                          **IQL_CHOICES[settings][task], **(overrides or {})})
    agent = IQL(config, data["observations"].shape[1:], data["actions"].shape[1:])
    agent.fit({k: data[k] for k in ("observations", "actions", "rewards", "next_observations",
                                    "terminals", "timeouts")}, steps, progress=False,
              checkpoint_path=checkpoint, validate=validate,
              validate_every=(validation_interval(max(1, steps), validation_points)
                              if validate else None))
    return agent


def _env_factory(task: str, setting: str, horizon: int, seed: int) -> Callable[[], RobosuiteEnv]:
    # The seed fixes what robosuite draws when it builds the task (Lift's cube size), so
    # every policy and the expert meet the same scenes. Checked here, not as a KeyError
    # when evaluate first builds an environment.
    if task not in TASKS:
        raise InputError(f"task must be one of {', '.join(TASKS)}; got {task!r}.")
    if setting not in CONTROLLER_SETTINGS:
        raise InputError(f"setting must be one of {', '.join(map(repr, CONTROLLER_SETTINGS))}; "
                         f"got {setting!r}.")
    gains = CONTROLLER_SETTINGS[setting]
    return lambda: RobosuiteEnv(task, gains, horizon=horizon, seed=seed)


def deploy(policy: Any, task: str, setting: str, episodes: int, seed: int,
           horizon: int = HORIZON) -> Any:
    """``oo.evaluate`` of ``policy``'s goals through the OSC with ``setting``'s gains."""
    agent = HierarchicalAgent(policy, EnvOSC(), 1, goal_low=-np.ones(7),
                              goal_high=np.ones(7))
    return evaluate(agent, _env_factory(task, setting, horizon, seed), episodes, seed,
                    record_infos=True, max_steps=horizon)


class _ExpertAgent:
    """The noise-free scripted expert, bound to the environment ``evaluate`` makes."""

    def __init__(self) -> None:
        self.expert: Any = None

    def bind(self, env: RobosuiteEnv) -> RobosuiteEnv:
        self.expert = make_expert(env)
        return env

    def reset(self) -> None:
        if self.expert is not None:
            self.expert.reset(None)

    def act(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(self.expert.act(observation))


def expert_reference(task: str, setting: str, episodes: int, seed: int,
                     horizon: int = HORIZON) -> Any:
    """``oo.evaluate`` of the noise-free scripted expert under ``setting``."""
    agent = _ExpertAgent()
    make = _env_factory(task, setting, horizon, seed)
    return evaluate(agent, lambda: agent.bind(make()), episodes, seed, record_infos=True,
                    max_steps=horizon, name="expert")


def sac_reference(task: str, setting: str, episodes: int, seed: int,
                  horizon: int = HORIZON, directory: str | None = None) -> Any:
    """``oo.evaluate`` of ``task``'s online SAC expert's deterministic policy under
    ``setting`` (the policy's commands go to the OSC as the IQL policies' goals do)."""
    from .sac_experts import default_directory, load_expert

    path = Path(directory or default_directory()) / task / "expert.pt"
    return deploy(load_expert(path), task, setting, episodes, seed, horizon)


def config_of(preset: Preset) -> TableConfig:
    """The :class:`TableConfig` of a preset (data, IQL and evaluation sizes)."""
    hidden = int(preset["hidden"])
    return TableConfig(
        noise_levels=tuple(float(n) for n in preset.budget().get("noise_levels", NOISE_LEVELS)),
        episodes_per_level=int(preset["episodes_per_level"]), horizon=int(preset["horizon"]),
        seeds=preset.seeds, iql_steps=int(preset["iql_steps"]),
        eval_episodes=int(preset["eval_episodes"]),
        iql_overrides={} if hidden == 256 else {"network": {"hidden_dims": (hidden, hidden)}},
        low_level_steps=int(preset["low_level_steps"]),
        reduced_episodes_per_level=int(preset["reduced_episodes_per_level"]), hidden=hidden,
        validation_episodes=int(preset.budget().get("validation_episodes", 1)),
        validation_points=int(preset.budget().get("validation_points", VALIDATION_POINTS)),
        data=str(preset.budget().get("data", "scripted")),
        iql=str(preset.budget().get("iql", "paper")),
        relabel_starts=str(preset.budget().get("relabel_starts", "multi")))


#: Budgets. ``quick``: a smoke run for CI (30-step episodes, two noise levels, 20 IQL
#: updates; seconds per cell). ``reduced``: what this 2-core machine affords, 5 episodes of
#: 500 steps per noise level (10,000 transitions per task), 2,000 IQL updates, 4 evaluation
#: episodes per seed and setting, 3 seeds; the HRL low level 5,000 updates; the reduced
#: Door data 2 of the 5 episodes per level. ``sac``: the paper's data, every transition of
#: the online SAC experts' replay buffers (Lift 1M, Door 750k; trained by
#: :mod:`.sac_experts`), the research code's IQL settings and one inverse start per window,
#: normalised by the SAC agent; IQL 100,000 updates with 10 validation points (to be
#: confirmed by the learning curves), 10 evaluation episodes per seed and setting, 3 seeds;
#: the reduced Door data 2 of every 5 consecutive episodes.
PRESETS = {
    "quick": Preset("quick", {"noise_levels": [0.0, 0.3], "episodes_per_level": 1,
                              "horizon": 30, "iql_steps": 20, "eval_episodes": 1,
                              "hidden": 32, "low_level_steps": 50,
                              "reduced_episodes_per_level": 1, "validation_episodes": 1,
                              "validation_points": 2},
                    seeds=(0,), description="smoke run: seconds per cell"),
    "reduced": Preset("reduced", {"noise_levels": list(NOISE_LEVELS), "episodes_per_level": 5,
                                  "horizon": HORIZON, "iql_steps": 2000, "eval_episodes": 4,
                                  "hidden": 256, "low_level_steps": 5000,
                                  "reduced_episodes_per_level": 2, "validation_episodes": 2},
                      seeds=(0, 1, 2),
                      description="scripted experts at 4 noise levels, 10k transitions per task"),
    "sac": Preset("sac", {"data": "sac", "iql": "research", "relabel_starts": "single",
                          "episodes_per_level": 5, "horizon": HORIZON, "iql_steps": 100_000,
                          "eval_episodes": 10, "hidden": 256, "low_level_steps": 5000,
                          "reduced_episodes_per_level": 2, "validation_episodes": 2,
                          "validation_points": 10},
                  seeds=(0, 1, 2),
                  description="the paper's data: the online SAC experts' replay buffers"),
}
PRESETS["sac-loop"] = Preset(
    "sac-loop", {**PRESETS["sac"].sizes, "iql": "research-loop"}, seeds=(0, 1, 2),
    description="sac with the research code's IQL loop: batches of 100, value target at "
                "the next state")

#: The table's columns: ``"<task> <learner>"``, grouped by task as the paper's Table 2;
#: the experts' own columns come last.
TABLE_COLUMNS = tuple(f"{t} {c}" for t in TASKS for c in COLUMNS) + tuple(
    f"{t} expert" for t in TASKS)
#: The paper's Table 3 column of each of our learners.
_TABLE3_COLUMN = {"OHIO": "OHIO", "Observed State": "Observed State",
                  "HRL-joint": "HRL joint goal", "HRL-reduced": "HRL reduced goal"}

#: The paper's figures on this table's grid: Table 2, Table 3's baselines under the
#: original controller, and its reduced-data row (Door OHIO and HRL-joint).
PAPER_TABLE = MappingProxyType({
    **TABLE2,
    **{("original", f"{t} {c}"): TABLE3[(t, p)] for t in TASKS
       for c, p in _TABLE3_COLUMN.items() if c != "OHIO"},
    **{(REDUCED_DATA, f"Door {c}"): TABLE3[(REDUCED_DATA, p)] for c, p in _TABLE3_COLUMN.items()
       if (REDUCED_DATA, p) in TABLE3}})


def _split(column: str) -> tuple[str, str]:
    task, learner = column.split(" ", 1)
    return task, learner


class RobosuiteDomain(Domain):
    """Tables 2 and 3 on the experiment runner: one cell per (controller, column, seed).

    Rows are the controller deployed (:data:`SETTINGS`) and Table 3's reduced-data row
    (:data:`REDUCED_DATA`: Door OHIO and Door HRL-joint on the cut dataset, original
    controller); columns ``"<task> <learner>"`` (IQL, OHIO, Observed State, HRL-joint,
    HRL-reduced; Observed State and the HRL columns only under the original controller,
    as in Table 3) and ``"<task> expert"`` (the noise-free scripted expert). Shared
    artefacts: each task's dataset, the expert's returns under the original controller
    (the normalisation reference), the training targets (OHIO's relabelled per deployed
    controller and dataset) and the IQL and Observed-State policies (trained once per
    seed, deployed under every row); OHIO's and the HRL columns' IQL checkpoints in the
    cell's folder (the HRL low level is trained in the cell, seconds to a minute).
    """

    name = "robosuite"
    paper_table = PAPER_TABLE
    rows = ROWS
    columns = TABLE_COLUMNS
    presets = PRESETS
    normalisation = ("robosuite Lift / Door, IQL; normalised score 100 × return / the "
                     "noise-free scripted expert's mean return under the original OSC on "
                     "the same evaluation resets (the paper: its online SAC agent's).")
    spread = "seeds"

    def normalisation_of(self, preset: str) -> str:
        """The ``sac`` data are normalised by the SAC agent, as the paper does."""
        if self.presets.get(preset) is not None and config_of(self.presets[preset]).data == "sac":
            return ("robosuite Lift / Door, IQL on the online SAC experts' replay buffers; "
                    "normalised score 100 × return / the online SAC agent's deterministic "
                    "mean return under the original OSC on the same evaluation resets (as "
                    "the paper).")
        return self.normalisation

    def grid(self, preset: Preset, seeds: Sequence[int]) -> list[Cell]:
        out = []
        for row in ROWS:
            for column in TABLE_COLUMNS:
                learner = _split(column)[1]
                if row == REDUCED_DATA:
                    if column not in ("Door OHIO", "Door HRL-joint"):
                        continue
                elif row != "original" and learner in ("Observed State", *HRL_GOALS):
                    continue
                family = {"OHIO": "OHIO", "IQL": "E2E"}.get(learner, learner)
                algorithm = "scripted" if learner == "expert" else "IQL"
                out += [self.cell(row, column, family, algorithm, s, preset) for s in seeds]
        return out

    def run_cell(self, cell: Cell, context: CellContext) -> CellOutcome:
        # The runner sets torch's threads to context.threads for the cell.
        cfg = replace(config_of(context.preset), threads=context.threads)
        task, learner = _split(cell.column)
        reduced = cell.dataset == REDUCED_DATA
        setting, seed = ("original" if reduced else cell.dataset), cell.seed
        seeds = tuple(context.preset.seeds)
        sac = cfg.data == "sac"
        data_key: tuple[Any, ...] = (
            ("dataset", task, "sac", cfg.horizon, _replay_digest(task, cfg)) if sac else
            ("dataset", task, cfg.noise_levels, cfg.episodes_per_level, cfg.horizon,
             cfg.data_seed))

        def expert_run(where: str, k: int) -> list[float]:
            if sac:
                return sac_reference(task, where, cfg.eval_episodes, eval_seed(k), cfg.horizon,
                                     cfg.sac_directory).returns.tolist()
            return expert_reference(task, where, cfg.eval_episodes, eval_seed(k),
                                    cfg.horizon).returns.tolist()

        def expert_returns(where: str) -> list[list[float]]:
            key = ("expert", task, where, seeds, cfg.eval_episodes, cfg.horizon)
            return context.shared((*key, *data_key) if sac else key,
                                  lambda: [expert_run(where, k) for k in seeds])

        reference = float(np.mean(expert_returns("original")))
        if learner == "expert":
            returns = (expert_returns(setting)[seeds.index(seed)] if seed in seeds
                       else expert_run(setting, seed))
            return CellOutcome(scores=returns, reference=reference, learner=False)
        if sac:
            # The replay chunks are the data on disk: the cache keeps a marker, not a copy.
            traj = context.shared(data_key, lambda: sac_dataset(task, cfg),
                                  save=lambda t, path: _write_marker(path, len(t)),
                                  load=lambda path: sac_dataset(task, cfg))
        else:
            traj = context.shared(data_key, lambda: collect_dataset(task, cfg))
        if reduced:
            traj = reduced_dataset(traj, cfg.reduced_episodes_per_level,
                                   cfg.episodes_per_level if sac else None)
            data_key = (*data_key, "reduced", cfg.reduced_episodes_per_level)
        metrics: dict[str, Any] = {"dataset": dict(traj.metadata), "transitions": len(traj)}
        if learner in HRL_GOALS:
            return self._run_hrl(cell, context, cfg, traj, task, HRL_GOALS[learner],
                                 reference, metrics)
        made_for = setting if learner == "OHIO" else None

        target_key = (*data_key, "targets", learner, made_for,
                      *(() if cfg.relabel_starts == "multi" else (cfg.relabel_starts,)))

        def build_targets() -> tuple[dict[str, np.ndarray], float]:
            t0 = time.perf_counter()
            # Relabelling a replay buffer takes hours: it keeps its completed chunks.
            folder = context.progress_dir(target_key) if sac and learner == "OHIO" else None
            out = training_targets(traj, learner, CONTROLLER_SETTINGS[made_for]
                                   if made_for else None, threads=cfg.threads,
                                   starts=cfg.relabel_starts, checkpoint=folder)
            return out, time.perf_counter() - t0

        targets, metrics["targets_seconds"] = context.shared(target_key, build_targets)
        if "residual" in targets:
            metrics["share_residual_over_1e-3"] = float(np.mean(targets["residual"] > 1e-3))
        # The setting the curve is scored under (module docstring).
        where = setting if learner == "OHIO" else "original"

        def validate(agent: Any) -> float:
            return float(deploy(agent, task, where, cfg.validation_episodes,
                                validation_seed(seed), cfg.horizon).mean)

        if learner == "OHIO":
            policy = train_iql(targets, task, seed, cfg.iql_steps, cfg.iql_overrides,
                               checkpoint=context.checkpoint_dir / "iql.pt", validate=validate,
                               validation_points=cfg.validation_points, settings=cfg.iql)
        else:
            policy_key = (*data_key, "policy", learner, seed, cfg.iql_steps,
                          repr(cfg.iql_overrides), "validation", cfg.validation_episodes,
                          cfg.validation_points, cfg.iql)
            # Shared by the rows; checkpointed where a killed run resumes it.
            progress = context.progress_dir(policy_key)

            def build_policy() -> Any:
                progress.mkdir(parents=True, exist_ok=True)
                return train_iql(targets, task, seed, cfg.iql_steps, cfg.iql_overrides,
                                 checkpoint=progress / "iql.pt", validate=validate,
                                 validation_points=cfg.validation_points, settings=cfg.iql)

            policy = context.shared(policy_key, build_policy,
                                    save=lambda agent, path: agent.save(path), load=_load_iql)
        result = deploy(policy, task, setting, cfg.eval_episodes, eval_seed(seed), cfg.horizon)
        metrics["success"] = (result.info_totals("success") > 0).astype(int).tolist()
        context.log.info("%s / %s / seed %d: return %.1f", setting, cell.column, seed,
                         result.mean)
        metrics["validation_setting"] = where
        return CellOutcome(scores=result.returns, reference=reference, metrics=metrics,
                           validation_curve=policy.validation_curve, learner=True)

    def _run_hrl(self, cell: Cell, context: CellContext, cfg: TableConfig, traj: Trajectories,
                 task: str, kind: str, reference: float,
                 metrics: dict[str, Any]) -> CellOutcome:
        """An HRL cell: the learned low level, IQL on its goals, deployment on torques."""
        t0 = time.perf_counter()
        low, fit = train_low_level(traj, kind, cell.seed, cfg.low_level_steps,
                                   hidden=cfg.hidden)
        metrics["low_level_seconds"] = time.perf_counter() - t0
        metrics["low_level_holdout"] = fit
        # The low level alone retracing the data's first episode (scripted: noise-free).
        if cfg.data == "sac":
            from .sac_experts import TRAIN_SEED_STREAM

            env_seed, reset_seed = int(traj.metadata["seed"]), TRAIN_SEED_STREAM * SEED_STRIDE
        else:
            env_seed, reset_seed = cfg.data_seed, int(traj.metadata["seed"]) * SEED_STRIDE
        metrics["low_level_retrace"] = track_episode(low, traj, 0, env_seed=env_seed,
                                                     reset_seed=reset_seed)
        targets, _ = hrl_targets(traj, kind, low.scale)
        policy = train_iql(targets, task, cell.seed, cfg.iql_steps, cfg.iql_overrides,
                           checkpoint=context.checkpoint_dir / "iql.pt",
                           validate=lambda agent: float(deploy_hrl(
                               agent, low, task, cfg.validation_episodes,
                               validation_seed(cell.seed), cfg.horizon).mean),
                           validation_points=cfg.validation_points, settings=cfg.iql)
        result = deploy_hrl(policy, low, task, cfg.eval_episodes, eval_seed(cell.seed),
                            cfg.horizon)
        metrics["success"] = (result.info_totals("success") > 0).astype(int).tolist()
        context.log.info("%s / %s / seed %d: return %.1f (low level held-out RMSE %.2f Nm, "
                         "%.3f of zero's)", cell.dataset, cell.column, cell.seed, result.mean,
                         fit["rmse"], fit["ratio"])
        return CellOutcome(scores=result.returns, reference=reference, metrics=metrics,
                           validation_curve=policy.validation_curve, learner=True)

    def claims(self, table: ResultTable) -> list[ClaimCheck]:
        return robosuite_claims(table)

    def views(self) -> dict[str, Callable[[ResultTable], str]]:
        """``"table3"``: :func:`table3_markdown`, the paper's Table 3 layout."""
        return {"table3": table3_markdown}


def _replay_digest(task: str, cfg: TableConfig) -> str:
    """sha256 of ``task``'s SAC run's ``replay.json`` (it lists every chunk's sha256)."""
    import hashlib

    from .sac_experts import default_directory

    path = Path(cfg.sac_directory or default_directory()) / task / "replay.json"
    if not path.exists():
        raise InputError(f"{path.parent} holds no SAC run; train it first with `python -m "
                         f"ohio_opt.problems.robosuite.sac_experts --task {task}`, or choose "
                         "the scripted data (data='scripted').")
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write_marker(path: Path, transitions: int) -> None:
    path.write_text(f"{transitions} transitions, read from the SAC run's replay chunks\n")


def _load_iql(path: Path) -> Any:
    from ohio_opt.rl import IQL

    return IQL.from_checkpoint(path)


def eval_seed(k: int) -> int:
    """First evaluation reset of IQL seed ``k`` (the expert's reference uses the same)."""
    return EVAL_SEED + SEED_STRIDE * k


def validation_seed(k: int) -> int:
    """First validation reset of IQL seed ``k`` (its validation curve's): never an
    evaluation reset for seeds below 99, as :data:`VALIDATION_SEED` lies 10^8 below
    :data:`EVAL_SEED` and each seed's resets run ``SEED_STRIDE`` apart."""
    return VALIDATION_SEED + SEED_STRIDE * k


def _is_expert(column: str) -> bool:
    return column.endswith(" expert")


def robosuite_claims(table: ResultTable) -> list[ClaimCheck]:
    """The paper's claims about Tables 2 and 3, checked on ``table`` and on the paper's
    numbers (three-valued, :mod:`ohio_opt.experiments.claims`; the expert columns are
    fixed policies).

    1. OHIO ≈ IQL under the original controller, per task
       (:func:`~ohio_opt.experiments.claims.near`: within 5 points or 2 standard errors).
    2. Under the modified stiffness OHIO keeps its level (its original-controller score,
       :func:`~ohio_opt.experiments.claims.keeps_level`): on Door while IQL collapses
       (:func:`~ohio_opt.experiments.claims.collapses`, against IQL's original score;
       paper 92.7 vs 18.6), on Lift while staying above IQL (paper 98.9 vs 86.8: IQL
       does not collapse there).
    3. Under the modified damping OHIO keeps its level while IQL collapses, per task.
    4. Observed State and the reduced-goal HRL fail: below 10 per task.
    5. OHIO beats a working joint-goal HRL under the original controller, per task: OHIO
       above HRL-joint, and HRL-joint a working learner
       (:func:`~ohio_opt.experiments.claims.works`; the paper's is at 77.4 / 84.3: beating a
       collapsed baseline is not the paper's claim).
    6. ... by more on reduced data: on Door's reduced data OHIO's gap over HRL-joint is
       positive and above the full data's, HRL-joint working there too.
    """
    def get(f: Figures, row: str, column: str) -> Figure | None:
        label = column if row == "original" else (
            f"{column} (reduced data)" if row == REDUCED_DATA else f"{column} ({row})")
        return f.get(row, column, label)

    def similar(task: str) -> Callable[[Figures], Verdict | None]:
        return lambda f: near(get(f, "original", f"{task} OHIO"),
                              get(f, "original", f"{task} IQL"))

    def robust(task: str, setting: str, iql_collapses: bool) -> Callable[[Figures],
                                                                         Verdict | None]:
        def rule(f: Figures) -> Verdict | None:
            ohio = get(f, setting, f"{task} OHIO")
            iql = get(f, setting, f"{task} IQL")
            return all_of([
                keeps_level(ohio, get(f, "original", f"{task} OHIO")),
                collapses(iql, get(f, "original", f"{task} IQL")) if iql_collapses
                else above(ohio, iql)])
        return rule

    def beats_hrl(task: str) -> Callable[[Figures], Verdict | None]:
        return lambda f: all_of([above(get(f, "original", f"{task} OHIO"),
                                       get(f, "original", f"{task} HRL-joint")),
                                 works(get(f, "original", f"{task} HRL-joint"))])

    def baselines_fail(f: Figures) -> Verdict | None:
        return all_of(below(get(f, "original", f"{t} {c}"), 10.0)
                      for c in ("Observed State", "HRL-reduced") for t in TASKS)

    rules: list[tuple[str, Callable[[Figures], Verdict | None]]] = []
    for task in TASKS:
        rules.append((f"{task}: OHIO ≈ IQL under the original controller (paper "
                      f"{_paper(('original', task, 'OHIO'))} vs "
                      f"{_paper(('original', task, 'IQL'))})", similar(task)))
    for setting in ("modified stiffness", "modified damping"):
        for task in TASKS:
            o, i = (_paper((setting, task, c)) for c in ("OHIO", "IQL"))
            iql_collapses = not (setting == "modified stiffness" and task == "Lift")
            words = "while IQL collapses" if iql_collapses else "and stays above IQL"
            rules.append((
                f"{task}: under the {setting} OHIO keeps its level {words} (paper {o} vs {i})",
                robust(task, setting, iql_collapses)))
    rules.append(("Observed State and the reduced-goal HRL fail (paper 0.1 / 0.4 and "
                  "0.02 / 0.07)", baselines_fail))
    for task in TASKS:
        o, h = (_paper(("original", task, c)) for c in ("OHIO", "HRL-joint"))
        rules.append((f"{task}: OHIO beats a working joint-goal HRL (paper {o} vs {h})",
                      beats_hrl(task)))

    def reduced(f: Figures) -> Verdict | None:
        full = [get(f, "original", f"Door {c}") for c in ("OHIO", "HRL-joint")]
        cut = [get(f, REDUCED_DATA, f"Door {c}") for c in ("OHIO", "HRL-joint")]
        if any(e is None for e in (*full, *cut)):
            return None
        gap_full = full[0] - full[1]  # type: ignore[operator]
        gap_cut = cut[0] - cut[1]  # type: ignore[operator]
        return all_of([above(gap_cut, 0.0, text=f"gap on reduced data {gap_cut.mean:.1f}"),
                       above(gap_cut, gap_full, text=f"against {gap_full.mean:.1f} on the "
                             "full data"), works(cut[1])])

    pc, ph = (_paper((REDUCED_DATA, "Door", c)) for c in ("OHIO", "HRL-joint"))
    po, pj = (_paper(("original", "Door", c)) for c in ("OHIO", "HRL-joint"))
    rules.append((f"Door: OHIO beats a working joint-goal HRL by more on reduced data (paper "
                  f"{pc} vs {ph}, gap {pc - ph:.1f} against {po - pj:.1f})", reduced))
    return [check(name, rule, table, PAPER_TABLE, fixed=_is_expert) for name, rule in rules]


def _paper(key: tuple[str, str, str]) -> float:
    row, task, learner = key
    return float(PAPER_TABLE[(row, f"{task} {learner}")].mean)


def table3_markdown(table: ResultTable, digits: int = 1) -> str:
    """The paper's Table 3 layout of ``table``: tasks by OHIO / Observed State / HRL columns.

    Rows Lift, Door (the original controller's entries) and Door reduced data; each entry
    ``ours (paper)``, "–" where a cell was not run or the paper has none.
    """
    head = ["task", *(_TABLE3_COLUMN[c] for c in _TABLE3_COLUMN)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, row, task in (("Lift", "original", "Lift"), ("Door", "original", "Door"),
                             (REDUCED_DATA, REDUCED_DATA, "Door")):
        cells = []
        for learner, paper_column in _TABLE3_COLUMN.items():
            entry = table.get(row, f"{task} {learner}")
            paper = TABLE3.get((label, paper_column))
            if entry is None and paper is None:
                cells.append("–")
                continue
            ours = "–" if entry is None else entry.text(digits)
            cells.append(ours if paper is None else f"{ours} ({paper})")
        lines.append("| " + " | ".join([label, *cells]) + " |")
    return "\n".join(lines)


#: The entry point of ``ohio run robosuite``.
DOMAIN = RobosuiteDomain()
