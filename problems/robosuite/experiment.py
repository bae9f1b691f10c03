"""The paper's Tables 2 and 3 on robosuite Lift and Door: data, relabelling, IQL, deployment.

One run per task:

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

Scores are ``100 × mean return / reference`` (``ohio_opt.evaluate.normalised_score``),
mean ± std over training seeds (each seed's score from its evaluation episodes). The
paper's reference is the return of its online RL (SAC) agent; here it is the noise-free
scripted expert's mean return under the original controller on the same evaluation
resets, the best behaviour policy available here. The expert's own score under every
controller setting is reported too (``expert`` rows).
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

import ohio_opt as oo
from ohio_opt import Trajectories
from ohio_opt.agent import HierarchicalAgent
from ohio_opt.errors import InputError
from ohio_opt.evaluate import evaluate, normalised_score
from ohio_opt.models.osc import OSCGains
from ohio_opt.problems.paper import TABLE2, TABLE3

from .collect import SEED_STRIDE, collect, episode_success
from .env import CONTROLLER_SETTINGS, HORIZON, TASKS, RobosuiteEnv
from .experts import NOISE_LEVELS, make_expert
from .inverses import observed_state_goals, osc_inverse, relabel_osc

__all__ = [
    "SETTINGS",
    "COLUMNS",
    "IQL_SETTINGS",
    "EVAL_SEED",
    "TableConfig",
    "QUICK",
    "EnvOSC",
    "collect_dataset",
    "concatenate",
    "training_targets",
    "train_iql",
    "deploy",
    "expert_reference",
    "run_task",
    "summarise",
    "markdown_tables",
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
    """Sizes of one run of Tables 2 and 3."""

    tasks: tuple[str, ...] = TASKS
    settings: tuple[str, ...] = SETTINGS
    columns: tuple[str, ...] = COLUMNS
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
        for name, given, known in (("tasks", self.tasks, TASKS),
                                   ("settings", self.settings, SETTINGS),
                                   ("columns", self.columns, COLUMNS)):
            unknown = [v for v in given if v not in known]
            if unknown or not given:
                raise InputError(f"{name} must be a non-empty subset of {known}, got "
                                 f"{list(given)}.")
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


#: CI-sized run (seconds per task): two noise levels, 30-step episodes, one seed.
QUICK = TableConfig(noise_levels=(0.0, 0.3), episodes_per_level=1, horizon=30, seeds=(0,),
                    iql_steps=20, eval_episodes=1,
                    iql_overrides={"network": {"hidden_dims": (32, 32)}})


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


def collect_dataset(task: str, cfg: TableConfig, cache: Path | None = None) -> Trajectories:
    """The task's behaviour data: ``cfg.episodes_per_level`` episodes per noise level."""
    path = None if cache is None else cache / f"{task}_data.npz"
    if path is not None and path.exists():
        return Trajectories.load(path)
    env = RobosuiteEnv(task, seed=cfg.data_seed, horizon=cfg.horizon)
    parts = [collect(env, cfg.episodes_per_level, noise=level, seed=cfg.data_seed * 16 + i)
             for i, level in enumerate(cfg.noise_levels)]
    env.close()
    success = [float(episode_success(p).mean()) for p in parts]
    traj = concatenate(parts, {**parts[0].metadata, "noise_levels": list(cfg.noise_levels),
                               "episodes_per_level": cfg.episodes_per_level,
                               "success_per_level": success})
    log.info("%s data: %d transitions, success per level %s", task, len(traj), success)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        traj.save(path)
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
              overrides: dict[str, Any] | None = None) -> Any:
    """IQL with the paper's robosuite settings on ``data`` (actions in ``[-1, 1]``)."""
    from ohio_opt.rl import IQL, IQLConfig

    config = IQLConfig(discount=0.97, actor_learning_rate=1e-3, critic_learning_rate=1e-3,
                       batch_size=256, target_update_rate=0.005, seed=seed,
                       log_interval=max(1, min(1000, steps)), **IQL_SETTINGS[task],
                       **(overrides or {}))
    agent = IQL(config, data["observations"].shape[1:], (7,))
    agent.fit({k: data[k] for k in ("observations", "actions", "rewards", "next_observations",
                                    "terminals", "timeouts")}, steps, progress=False)
    return agent


def _env_factory(task: str, setting: str, horizon: int, seed: int) -> Callable[[], RobosuiteEnv]:
    # The seed fixes what robosuite draws when it builds the task (Lift's cube size), so
    # every policy and the expert meet the same scenes.
    return lambda: RobosuiteEnv(task, CONTROLLER_SETTINGS[setting], horizon=horizon,
                                seed=seed)


def _result_row(result: Any, reference: float) -> dict[str, Any]:
    success = result.info_totals("success") > 0
    return {"returns": result.returns.tolist(), "success": success.astype(int).tolist(),
            "score": normalised_score(result.returns, reference),
            "seconds": result.seconds}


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


def _policy_targets(cfg: TableConfig) -> list[tuple[str, str | None]]:
    """(column, setting the targets are made for) pairs: one policy each per seed."""
    out: list[tuple[str, str | None]] = []
    for column in cfg.columns:
        if column == "OHIO":
            out += [(column, s) for s in cfg.settings]
        else:
            out.append((column, None))
    return out


def _deployed_to(column: str, made_for: str | None, cfg: TableConfig) -> list[str]:
    """The settings a policy is evaluated under: OHIO's under the one its goals were
    recovered for, IQL's under every one, Observed State's under the original only (Table
    3's column)."""
    if made_for is not None:
        return [made_for]
    if column == "Observed State":
        return [s for s in cfg.settings if s == "original"]
    return list(cfg.settings)


def run_task(task: str, cfg: TableConfig, out: Path | None = None) -> dict[str, Any]:
    """Every cell of ``task``: the expert per setting, then each column × setting × seed.

    With ``out``, the dataset, relabelled targets and every finished cell are saved under
    ``out / task`` and a rerun resumes from them.
    """
    if task not in cfg.tasks:
        raise InputError(f"task {task!r} is not in the config's tasks {cfg.tasks}.")
    folder = None if out is None else Path(out) / task
    cells_dir = None if folder is None else folder / "cells"
    if cells_dir is not None:
        cells_dir.mkdir(parents=True, exist_ok=True)

    def cached(name: str, make: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        path = None if cells_dir is None else cells_dir / f"{name}.json"
        if path is not None and path.exists():
            return dict(json.loads(path.read_text()))
        t0 = time.perf_counter()
        value = make()
        value["wall_s"] = time.perf_counter() - t0
        if path is not None:
            path.write_text(json.dumps(value))
        log.info("%s %s: %s", task, name, {k: v for k, v in value.items()
                                           if k in ("score", "wall_s")})
        return value

    t_start = time.perf_counter()

    def eval_seed(k: int) -> int:
        return EVAL_SEED + SEED_STRIDE * k

    def expert_rows(setting: str) -> dict[str, Any]:
        results = [expert_reference(task, setting, cfg.eval_episodes, eval_seed(k),
                                    cfg.horizon) for k in cfg.seeds]
        return {"per_seed": [{"returns": r.returns.tolist(),
                              "success": (r.info_totals("success") > 0).astype(int).tolist()}
                             for r in results]}

    experts = {
        setting: cached(f"expert_{setting.replace(' ', '_')}",
                        lambda s=setting: expert_rows(s))  # type: ignore[misc]
        for setting in dict.fromkeys(("original", *cfg.settings))}
    reference = float(np.mean([x for p in experts["original"]["per_seed"]
                               for x in p["returns"]]))
    t0 = time.perf_counter()
    traj = collect_dataset(task, cfg, folder)
    data_s = time.perf_counter() - t0
    cells: dict[str, Any] = {}
    relabel_s: dict[str, float] = {}
    made: dict[tuple[str, str | None], dict[str, np.ndarray]] = {}

    def targets_of(column: str, made_for: str | None) -> dict[str, np.ndarray]:
        if (column, made_for) not in made:
            t1 = time.perf_counter()
            made[(column, made_for)] = _targets(traj, column, made_for, cfg.threads, folder)
            relabel_s[f"{column} {made_for or ''}".strip()] = time.perf_counter() - t1
        return made[(column, made_for)]

    # Seeds outermost: a run stopped early leaves whole tables for the seeds it finished.
    for k in cfg.seeds:
        for column, made_for in _policy_targets(cfg):
            names = {s: f"{column.replace(' ', '_')}_{s.replace(' ', '_')}_seed{k}"
                     for s in _deployed_to(column, made_for, cfg)}
            if all(cells_dir is not None and (cells_dir / f"{n}.json").exists()
                   for n in names.values()):
                cells.update({n: json.loads((cells_dir / f"{n}.json").read_text())
                              for n in names.values()} if cells_dir is not None else {})
                continue
            targets = targets_of(column, made_for)
            t1 = time.perf_counter()
            policy = train_iql(targets, task, k, cfg.iql_steps, cfg.iql_overrides)
            train_s = time.perf_counter() - t1
            for s, name in names.items():
                def run(s: str = s, k: int = k, policy: Any = policy, train_s: float = train_s,
                        targets: dict[str, np.ndarray] = targets) -> dict[str, Any]:
                    result = deploy(policy, task, s, cfg.eval_episodes, eval_seed(k),
                                    cfg.horizon)
                    row = _result_row(result, reference)
                    row["train_s"] = train_s
                    if "residual" in targets:
                        row["share_residual_over_1e-3"] = float(
                            np.mean(targets["residual"] > 1e-3))
                    return row
                cells[name] = cached(name, run)
    return {"task": task, "config": _jsonable_config(cfg), "reference": reference,
            "experts": experts, "cells": cells, "data": traj.metadata,
            "wall_s": {"total": time.perf_counter() - t_start, "data": data_s,
                       **{f"relabel {k}": v for k, v in relabel_s.items()}}}


def _targets(traj: Trajectories, column: str, made_for: str | None, threads: int,
             folder: Path | None) -> dict[str, np.ndarray]:
    """:func:`training_targets`, saved in ``folder`` (and read back from there)."""
    path = None if folder is None else folder / (
        f"targets_{column.replace(' ', '_')}_{str(made_for).replace(' ', '_')}.npz")
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    gains = CONTROLLER_SETTINGS[made_for] if made_for else None
    targets = training_targets(traj, column, gains, threads=threads)
    if path is not None:
        np.savez(path, **cast(dict[str, Any], targets))
    return targets


def _jsonable_config(cfg: TableConfig) -> dict[str, Any]:
    return json.loads(json.dumps(asdict(cfg), default=list))


def _mean_std(values: list[float]) -> tuple[float, float]:
    return float(np.mean(values)), float(np.std(values))


def summarise(run: dict[str, Any]) -> dict[tuple[str, str], tuple[float, float, float]]:
    """``(setting, column) -> (score mean, score std over seeds, success rate)``, with
    ``column="expert"`` for the scripted expert's rows."""
    cfg, ref = run["config"], run["reference"]
    out: dict[tuple[str, str], tuple[float, float, float]] = {}
    for setting, value in run["experts"].items():
        scores = [normalised_score(p["returns"], ref) for p in value["per_seed"]]
        success = float(np.mean([x for p in value["per_seed"] for x in p["success"]]))
        out[(setting, "expert")] = (*_mean_std(scores), success)
    for column in cfg["columns"]:
        for setting in cfg["settings"]:
            rows = [run["cells"].get(f"{column.replace(' ', '_')}_{setting.replace(' ', '_')}"
                                     f"_seed{k}") for k in cfg["seeds"]]
            rows = [r for r in rows if r is not None]
            if rows:
                success = float(np.mean([x for r in rows for x in r["success"]]))
                out[(setting, column)] = (*_mean_std([r["score"] for r in rows]), success)
    return out


def _cell(value: tuple[float, float, float] | None) -> str:
    if value is None:
        return "–"
    return f"{value[0]:.1f} ± {value[1]:.1f} ({100 * value[2]:.0f}% succ.)"


def markdown_tables(runs: dict[str, dict[str, Any]]) -> str:
    """Tables 2 and 3 and the experts' rows as markdown, the paper's figures beside ours."""
    summaries = {task: summarise(run) for task, run in runs.items()}
    lines = ["## Table 2: IQL vs OHIO, normalised to the scripted expert (original OSC)", "",
             "| controller at deployment | task | IQL (ours) | IQL (paper) | OHIO (ours) "
             "| OHIO (paper) |", "|---|---|---|---|---|---|"]
    for setting in SETTINGS:
        for task, summary in summaries.items():
            if not any(k[0] == setting for k in summary):
                continue
            paper = [TABLE2.get((setting, f"{task} {c}")) for c in ("IQL", "OHIO")]
            lines.append(f"| {setting} | {task} | {_cell(summary.get((setting, 'IQL')))} | "
                         f"{paper[0] or '–'} | {_cell(summary.get((setting, 'OHIO')))} | "
                         f"{paper[1] or '–'} |")
    lines += ["", "## Table 3: baselines (original controller)", "",
              "| task | OHIO (ours) | OHIO (paper) | Observed State (ours) | "
              "Observed State (paper) | HRL joint goal (paper) | HRL reduced goal (paper) |",
              "|---|---|---|---|---|---|---|"]
    for task, summary in summaries.items():
        p = {c: TABLE3.get((task, c)) for c in ("OHIO", "Observed State", "HRL joint goal",
                                                "HRL reduced goal")}
        lines.append(f"| {task} | {_cell(summary.get(('original', 'OHIO')))} | "
                     f"{p['OHIO'] or '–'} | {_cell(summary.get(('original', 'Observed State')))}"
                     f" | {p['Observed State'] or '–'} | {p['HRL joint goal'] or '–'} | "
                     f"{p['HRL reduced goal'] or '–'} |")
    lines += ["", "## The scripted expert under each controller (normalised the same way)", "",
              "| controller | " + " | ".join(summaries) + " |",
              "|---|" + "---|" * len(summaries)]
    for setting in SETTINGS:
        lines.append(f"| {setting} | " + " | ".join(
            _cell(s.get((setting, "expert"))) for s in summaries.values()) + " |")
    lines += ["", "References (the 100 of each task's scores): the noise-free scripted "
              "expert's mean return under the original OSC on the evaluation resets: "
              + ", ".join(f"{t} {r['reference']:.1f}" for t, r in runs.items()) + "."]
    return "\n".join(lines)
