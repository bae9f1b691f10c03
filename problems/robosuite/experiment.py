"""The paper's Tables 2 and 3 on robosuite Lift and Door: data, relabelling, IQL, deployment.

``DOMAIN`` is the table on the experiment runner (``ohio run robosuite --preset P``,
``ohio results table robosuite --preset P``): rows are the controller deployed, columns
``"<task> <learner>"``, one cell per seed; see :class:`RobosuiteDomain`. Per task:

1. **Data**: the task's scripted expert (:mod:`.experts`) under the original OSC, the same
   number of episodes at every exploration-noise level of ``TableConfig.noise_levels``
   (expert … poor), concatenated into one ``Trajectories`` (torques as actions, the sent
   commands, substep states and initial joints as fields). The paper's data are the replay
   buffers of online SAC runs (1,500 / 2,000 episodes); these stand in for them because
   SAC to convergence costs about 1M environment steps per task, hours per core here.
2. **Targets** per column: ``"IQL"`` the raw commands the behaviour policy sent (the
   paper's IQL on raw actions, the same for every deployed controller); ``"OHIO"`` the
   commands recovered by :func:`~.inverses.relabel_osc` with the inverse of the
   controller *deployed* in that row (the goals that reproduce the logged torques under
   the original, modified-stiffness or modified-damping OSC); ``"Observed State"`` the
   command toward the observed next pose (:func:`~.inverses.observed_state_goals`),
   deployed under the original controller only (Table 3's column). The gripper command
   is logged and appended unchanged (the OSC does not drive it).
3. **IQL** (``ohio_opt.rl.IQL``) on each target set with the paper's settings: learning
   rate 1e-3 (actor and critics), γ 0.97, batch 256, temperature 3 / 1 and expectile
   0.7 / 0.9 (Lift / Door); one policy per (task, column, controller the targets are made
   for, seed). ``IQL`` and ``Observed State`` targets do not depend on the deployed
   controller, so one policy per seed serves every row.
4. **Deployment** through ``ohio_opt.evaluate`` with a
   :class:`~ohio_opt.agent.HierarchicalAgent`: one goal (the 6-D pose command and the
   gripper) per control step, decoded from the policy's ``[-1, 1]`` outputs; the low
   level is robosuite's own OSC with the row's gains, which turns the goal into torques at
   each of the step's 5 substeps inside ``env.step`` (:class:`EnvOSC` hands the goal to it).

Scores are ``100 × return / reference``, mean over seeds ± std over the seeds' means.
The paper's reference is the return of its online RL (SAC) agent; here it is the
noise-free scripted expert's mean return under the original controller on the same
evaluation resets (every seed's), the best behaviour policy available here. The expert's
own score under every controller setting is a column too (``"<task> expert"``).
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
from ohio_opt.models.osc import OSCGains
from ohio_opt.problems.paper import TABLE2, TABLE3

from .collect import SEED_STRIDE, collect, episode_success
from .env import CONTROLLER_SETTINGS, HORIZON, TASKS, RobosuiteEnv
from .experts import NOISE_LEVELS, make_expert
from .inverses import observed_state_goals, osc_inverse, relabel_osc

__all__ = [
    "SETTINGS",
    "COLUMNS",
    "TABLE_COLUMNS",
    "IQL_SETTINGS",
    "EVAL_SEED",
    "PRESETS",
    "PAPER_TABLE",
    "TableConfig",
    "config_of",
    "EnvOSC",
    "collect_dataset",
    "concatenate",
    "training_targets",
    "train_iql",
    "deploy",
    "expert_reference",
    "eval_seed",
    "RobosuiteDomain",
    "robosuite_claims",
    "DOMAIN",
]

log = logging.getLogger(__name__)

#: Controller settings at deployment (the rows of Table 2).
SETTINGS = tuple(CONTROLLER_SETTINGS)
#: Learners (the columns): IQL on raw commands, OHIO, Observed State.
COLUMNS = ("IQL", "OHIO", "Observed State")
#: The paper's IQL settings per task (temperature, expectile); the rest in :func:`train_iql`.
IQL_SETTINGS: dict[str, dict[str, Any]] = {"Lift": {"temperature": 3.0, "expectile": 0.7},
                "Door": {"temperature": 1.0, "expectile": 0.9}}
#: Evaluation resets start here (the datasets use seed streams ``data_seed * SEED_STRIDE``
#: onward with small ``data_seed``, far below).
EVAL_SEED = 900_000_000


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

    def __post_init__(self) -> None:
        for name in ("episodes_per_level", "horizon", "iql_steps", "eval_episodes", "threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}.")
        if not self.seeds or not self.noise_levels:
            raise InputError("seeds and noise_levels must be non-empty.")
        if any(not np.isfinite(n) or n < 0 for n in self.noise_levels):
            raise InputError(f"noise_levels must be non-negative, got {self.noise_levels}.")
        if self.horizon > HORIZON:
            raise InputError(f"horizon must be at most {HORIZON}, got {self.horizon}.")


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


def training_targets(traj: Trajectories, column: str, gains: OSCGains | None = None, *,
                     threads: int = 1) -> dict[str, np.ndarray]:
    """The offline-RL transitions of ``column``: actions in ``[-1, 1]`` (7: pose, gripper).

    ``gains`` (OHIO only) is the controller the goals are recovered for.
    """
    if column not in COLUMNS:
        raise InputError(f"column must be one of {COLUMNS}, got {column!r}.")
    base = {k: traj[k] for k in ("observations", "rewards", "next_observations",
                                 "terminals", "timeouts")}
    gripper = traj.commands[:, 6:7]
    if column == "IQL":
        return {**base, "actions": np.clip(traj.commands, -1.0, 1.0)}
    if column == "Observed State":
        return {**base, "actions": np.hstack([observed_state_goals(traj), gripper])}
    gains = gains or CONTROLLER_SETTINGS["original"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        ds = relabel_osc(traj, osc_inverse(gains), progress=False, threads=threads)
    rows = ds.start_index
    return {"observations": ds.observations, "rewards": ds.rewards,
            "next_observations": ds.next_observations, "terminals": ds.terminals,
            "timeouts": ds.timeouts,
            "actions": np.hstack([ds.goals, gripper[rows]]),
            "residual": np.asarray(ds.residual)}


def train_iql(data: dict[str, np.ndarray], task: str, seed: int, steps: int,
              overrides: dict[str, Any] | None = None, checkpoint: Path | None = None) -> Any:
    """IQL with the paper's robosuite settings on ``data`` (actions in ``[-1, 1]``).

    With ``checkpoint`` training is checkpointed there and resumes from it.
    """
    from ohio_opt.rl import IQL, IQLConfig

    config = IQLConfig(discount=0.97, actor_learning_rate=1e-3, critic_learning_rate=1e-3,
                       batch_size=256, target_update_rate=0.005, seed=seed,
                       log_interval=max(1, min(1000, steps)), **IQL_SETTINGS[task],
                       **(overrides or {}))
    agent = IQL(config, data["observations"].shape[1:], data["actions"].shape[1:])
    agent.fit({k: data[k] for k in ("observations", "actions", "rewards", "next_observations",
                                    "terminals", "timeouts")}, steps, progress=False,
              checkpoint_path=checkpoint)
    return agent


def _env_factory(task: str, setting: str, horizon: int, seed: int) -> Callable[[], RobosuiteEnv]:
    # The seed fixes what robosuite draws when it builds the task (Lift's cube size), so
    # every policy and the expert meet the same scenes.
    return lambda: RobosuiteEnv(task, CONTROLLER_SETTINGS[setting], horizon=horizon,
                                seed=seed)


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


def config_of(preset: Preset) -> TableConfig:
    """The :class:`TableConfig` of a preset (data, IQL and evaluation sizes)."""
    hidden = int(preset["hidden"])
    return TableConfig(
        noise_levels=tuple(float(n) for n in preset["noise_levels"]),
        episodes_per_level=int(preset["episodes_per_level"]), horizon=int(preset["horizon"]),
        seeds=preset.seeds, iql_steps=int(preset["iql_steps"]),
        eval_episodes=int(preset["eval_episodes"]),
        iql_overrides={} if hidden == 256 else {"network": {"hidden_dims": (hidden, hidden)}})


#: Budgets. ``quick``: a smoke run for CI (30-step episodes, two noise levels, 20 IQL
#: updates; seconds per cell). ``reduced``: what this 2-core machine affords, 5 episodes of
#: 500 steps per noise level (10,000 transitions per task), 2,000 IQL updates, 4 evaluation
#: episodes per seed and setting, 3 seeds. The paper's budget (SAC replay buffers of
#: 750k-1M transitions) is not offered: its behaviour data cannot be made here.
PRESETS = {
    "quick": Preset("quick", {"noise_levels": [0.0, 0.3], "episodes_per_level": 1,
                              "horizon": 30, "iql_steps": 20, "eval_episodes": 1,
                              "hidden": 32}, seeds=(0,), description="smoke run: seconds per cell"),
    "reduced": Preset("reduced", {"noise_levels": list(NOISE_LEVELS), "episodes_per_level": 5,
                                  "horizon": HORIZON, "iql_steps": 2000, "eval_episodes": 4,
                                  "hidden": 256}, seeds=(0, 1, 2),
                      description="scripted experts at 4 noise levels, 10k transitions per task"),
}

#: The table's columns: ``"<task> <learner>"``; the experts' own rows come last.
TABLE_COLUMNS = tuple(f"{t} {c}" for c in ("IQL", "OHIO") for t in TASKS) + tuple(
    f"{t} Observed State" for t in TASKS) + tuple(f"{t} expert" for t in TASKS)

#: The paper's figures on this table's grid: Table 2, and Table 3's Observed State under
#: the original controller.
PAPER_TABLE = MappingProxyType({
    **TABLE2, **{("original", f"{t} Observed State"): TABLE3[(t, "Observed State")]
                 for t in TASKS}})


def _split(column: str) -> tuple[str, str]:
    task, learner = column.split(" ", 1)
    return task, learner


class RobosuiteDomain(Domain):
    """Tables 2 and 3 on the experiment runner: one cell per (controller, column, seed).

    Rows are the controller deployed (:data:`SETTINGS`), columns ``"<task> <learner>"``
    (IQL, OHIO, Observed State; Observed State only under the original controller, its
    Table 3 column) and ``"<task> expert"`` (the noise-free scripted expert). Shared
    artefacts: each task's dataset, the expert's returns under the original controller
    (the normalisation reference), the training targets (OHIO's relabelled per deployed
    controller) and the IQL and Observed-State policies (trained once per seed, deployed
    under every row); OHIO's IQL checkpoints in the cell's folder.
    """

    name = "robosuite"
    paper_table = PAPER_TABLE
    rows = SETTINGS
    columns = TABLE_COLUMNS
    presets = PRESETS
    normalisation = ("robosuite Lift / Door, IQL; normalised score 100 × return / the "
                     "noise-free scripted expert's mean return under the original OSC on "
                     "the same evaluation resets (the paper: its online SAC agent's).")
    spread = "seeds"

    def grid(self, preset: Preset, seeds: Sequence[int]) -> list[Cell]:
        out = []
        for row in SETTINGS:
            for column in TABLE_COLUMNS:
                learner = _split(column)[1]
                if learner == "Observed State" and row != "original":
                    continue
                family = {"OHIO": "OHIO", "IQL": "E2E"}.get(learner, learner)
                algorithm = "scripted" if learner == "expert" else "IQL"
                out += [self.cell(row, column, family, algorithm, s, preset) for s in seeds]
        return out

    def run_cell(self, cell: Cell, context: CellContext) -> CellOutcome:
        # The runner sets torch's threads to context.threads for the cell.
        cfg = replace(config_of(context.preset), threads=context.threads)
        task, learner = _split(cell.column)
        setting, seed = cell.dataset, cell.seed
        seeds = tuple(context.preset.seeds)
        data_key = ("dataset", task, cfg.noise_levels, cfg.episodes_per_level, cfg.horizon,
                    cfg.data_seed)

        def expert_returns(where: str) -> list[list[float]]:
            return context.shared(
                ("expert", task, where, seeds, cfg.eval_episodes, cfg.horizon),
                lambda: [expert_reference(task, where, cfg.eval_episodes, eval_seed(k),
                                          cfg.horizon).returns.tolist() for k in seeds])

        reference = float(np.mean(expert_returns("original")))
        if learner == "expert":
            returns = expert_returns(setting)[seeds.index(seed)] if seed in seeds else (
                expert_reference(task, setting, cfg.eval_episodes, eval_seed(seed),
                                 cfg.horizon).returns.tolist())
            return CellOutcome(scores=returns, reference=reference)
        traj = context.shared(data_key, lambda: collect_dataset(task, cfg))
        made_for = setting if learner == "OHIO" else None
        metrics: dict[str, Any] = {"dataset": dict(traj.metadata), "transitions": len(traj)}

        def build_targets() -> tuple[dict[str, np.ndarray], float]:
            t0 = time.perf_counter()
            out = training_targets(traj, learner, CONTROLLER_SETTINGS[made_for]
                                   if made_for else None, threads=cfg.threads)
            return out, time.perf_counter() - t0

        targets, metrics["targets_seconds"] = context.shared(
            (*data_key, "targets", learner, made_for), build_targets)
        if "residual" in targets:
            metrics["share_residual_over_1e-3"] = float(np.mean(targets["residual"] > 1e-3))
        if learner == "OHIO":
            policy = train_iql(targets, task, seed, cfg.iql_steps, cfg.iql_overrides,
                               checkpoint=context.checkpoint_dir / "iql.pt")
        else:
            policy = context.shared(
                (*data_key, "policy", learner, seed, cfg.iql_steps, repr(cfg.iql_overrides)),
                lambda: train_iql(targets, task, seed, cfg.iql_steps, cfg.iql_overrides),
                save=lambda agent, path: agent.save(path), load=_load_iql)
        result = deploy(policy, task, setting, cfg.eval_episodes, eval_seed(seed), cfg.horizon)
        metrics["success"] = (result.info_totals("success") > 0).astype(int).tolist()
        context.log.info("%s / %s / seed %d: return %.1f", setting, cell.column, seed,
                         result.mean)
        return CellOutcome(scores=result.returns, reference=reference, metrics=metrics)

    def claims(self, table: ResultTable) -> list[ClaimCheck]:
        return robosuite_claims(table)


def _load_iql(path: Path) -> Any:
    from ohio_opt.rl import IQL

    return IQL.from_checkpoint(path)


def eval_seed(k: int) -> int:
    """First evaluation reset of IQL seed ``k`` (the expert's reference uses the same)."""
    return EVAL_SEED + SEED_STRIDE * k


def robosuite_claims(table: ResultTable) -> list[ClaimCheck]:
    """The paper's claims about Tables 2 and 3, checked on ``table``.

    1. OHIO ≈ IQL under the original controller: per task, the gap is at most twice the
       larger seed-level standard deviation, and at least 10 points.
    2. IQL on raw commands loses under the modified damping while OHIO holds: per task,
       OHIO above IQL there.
    3. Observed State fails: below 10 per task.
    """
    out = []
    for task in TASKS:
        iql, ohio = table.get("original", f"{task} IQL"), table.get("original", f"{task} OHIO")
        name = f"{task}: OHIO ≈ IQL under the original controller"
        if iql is None or ohio is None:
            out.append(ClaimCheck(name, None))
        else:
            tol = max(2.0 * max(iql.std_seeds, ohio.std_seeds), 10.0)
            out.append(ClaimCheck(name, abs(iql.mean - ohio.mean) <= tol,
                                  f"ours {ohio.mean:.1f} vs {iql.mean:.1f} (tolerance "
                                  f"{tol:.1f})"))
    for task in TASKS:
        iql = table.get("modified damping", f"{task} IQL")
        ohio = table.get("modified damping", f"{task} OHIO")
        paper = [PAPER_TABLE[("modified damping", f"{task} {c}")].mean for c in ("IQL", "OHIO")]
        name = (f"{task}: under the modified damping OHIO holds where IQL drops (paper "
                f"{paper[1]} vs {paper[0]})")
        out.append(ClaimCheck(name, None) if iql is None or ohio is None else ClaimCheck(
            name, ohio.mean > iql.mean, f"ours {ohio.mean:.1f} vs {iql.mean:.1f}"))
    obs = [table.get("original", f"{t} Observed State") for t in TASKS]
    out.append(ClaimCheck(
        "Observed State fails (paper 0.1 / 0.4)",
        None if any(o is None for o in obs) else all(o.mean < 10 for o in obs if o),
        " / ".join(f"{o.mean:.1f}" for o in obs if o is not None)))
    return out


#: The entry point of ``ohio run robosuite``.
DOMAIN = RobosuiteDomain()
