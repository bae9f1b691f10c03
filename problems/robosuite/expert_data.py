"""The paper's Door expert-data table: HIL, OHIO-IL, HRL and OHIO-IQL on expert demonstrations.

``DOMAIN`` is the table on the experiment runner (``ohio run robosuite_door_expert --preset
P``): rows are the dataset, columns the learner, one cell per seed (:class:`DoorExpertDomain`).

Datasets (``ExpertDataConfig.data``): ``"sac"`` (the paper's) the deterministic policies of
online SAC experts (:mod:`.sac_experts`), one trained under each controller setting
(``python -m ohio_opt.problems.robosuite.sac_experts --task Door --controller SETTING``);
``"scripted"`` (a named option, the ``reduced`` and ``quick`` presets') the noise-free
scripted Door expert of :mod:`.experts`. Either is logged by :func:`~.collect.collect` with
the torques and substep states the inverse needs:

- ``"expert"``: ``expert_episodes`` episodes under the original OSC;
- ``"combined"``: ``episodes_per_controller`` episodes under each of the original, the
  modified-stiffness (kp = [150, 150, 150, 50, 50, 50]) and the modified-damping
  (damping ratio [3, 3, 3, 1, 1, 1]) OSC, concatenated; the field ``controller`` holds each
  row's controller (an index into :data:`COMBINED_SETTINGS`, constant over an episode) and
  the metadata its name. The expert reads the controller's damping ratio and adapts to it
  (it leads its commands ``ζ`` times more under the overdamped OSC), so the same scene
  makes different commands under different controllers.

The original block of ``"combined"`` is the ``"expert"`` dataset's own block when both have
the same number of episodes (the same seed stream; the ``reduced`` preset), a separate
collection otherwise. The paper's experts are three online RL agents, each trained under
its controller (the ``sac`` data).

Reading of the table (the paper's appendix): every policy is **deployed under the original
OSC**. HIL ("hierarchical imitation learning") clones the logged high-level commands
(the raw actions); on the combined data those commands were made for three different
controllers, so for the deployed original OSC they disagree with each other (the damped
expert leads its approach commands three times more than the original one). OHIO
relabels every transition with the command that reproduces its logged torques under the
deployed original OSC (:func:`~.inverses.relabel_osc`, Gauss-Newton), so all three
experts' transitions become consistent goals for the controller the policy meets.
OHIO-IL clones those goals (``ohio_opt.rl.BC``), OHIO-IQL runs IQL on them
(:func:`~.experiment.train_iql`, the paper's Door settings). HRL is a learned high level
over a learned low level (:mod:`.hrl`, Table 3's "HRL joint goal"): IQL on the joint
position one control step later as the goal, over an MLP fitted to the logged torques
(state and goal to the 5 substeps' torques), deployed through robosuite's joint-torque
controller (:func:`~.hrl.train_low_level`, :func:`~.hrl.deploy_hrl`).

Deployment is :func:`~.experiment.deploy` (one goal per control step through robosuite's
OSC with the original gains). Scores are ``100 × return / reference``, mean over seeds ±
std over the seeds' means; the reference is the original-controller expert's mean return
under the original OSC on the same evaluation resets (SAC data: the online SAC agent's
deterministic policy, :func:`~.experiment.sac_reference`, as the paper normalises; scripted
data: the noise-free scripted expert, :func:`~.experiment.expert_reference`). OHIO's
inverse and the IQL settings follow ``relabel_starts`` and ``iql`` as in Table 2
(:class:`~.experiment.TableConfig`). Every cell trains a learner
and records its validation curve: the deployed policy's mean return on
``validation_episodes`` resets from :func:`~.experiment.validation_seed` (never the
evaluation resets) before training and every ``steps / validation_points`` updates (raw
returns; the quick preset's 2 points are too few to judge), from which the record's
``converged`` is judged.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ohio_opt import Trajectories
from ohio_opt.errors import InputError
from ohio_opt.experiments import (
    Cell,
    CellContext,
    CellOutcome,
    ClaimCheck,
    Domain,
    Preset,
    ResultTable,
)
from ohio_opt.experiments.claims import Figures, Verdict, above, all_of, at_least, check, works
from ohio_opt.experiments.convergence import VALIDATION_POINTS, validation_interval
from ohio_opt.problems.paper import TABLE_DOOR_EXPERT

from .collect import collect, episode_success
from .env import CONTROLLER_SETTINGS, HORIZON, RobosuiteEnv
from .experiment import (
    TableConfig,
    check_positive_fields,
    concatenate,
    deploy,
    eval_seed,
    expert_reference,
    sac_reference,
    train_iql,
    training_targets,
    validation_seed,
)
from .hrl import deploy_hrl, hrl_targets, train_low_level

__all__ = [
    "TASK",
    "HRL_GOAL",
    "DEPLOYED",
    "ROWS",
    "COLUMNS",
    "COMBINED_SETTINGS",
    "PRESETS",
    "ExpertDataConfig",
    "config_of",
    "collect_block",
    "sac_expert_path",
    "expert_dataset",
    "combined_dataset",
    "learner_targets",
    "train_bc",
    "DoorExpertDomain",
    "expert_data_claims",
    "DOMAIN",
]

log = logging.getLogger(__name__)

TASK = "Door"
#: The goal space of the HRL column's learned low level (:mod:`.hrl`).
HRL_GOAL = "joint"
#: The controller every policy is deployed under.
DEPLOYED = "original"
#: The datasets (the table's rows).
ROWS = ("expert", "combined")
#: The learners (the table's columns).
COLUMNS = ("HIL", "OHIO-IL", "HRL", "OHIO-IQL")
#: The controllers of the combined dataset's blocks, in order (the ``controller`` field).
COMBINED_SETTINGS = ("original", "modified stiffness", "modified damping")
#: The paper's entries per row: the expert-only row has HIL and OHIO-IL only.
_ROW_COLUMNS = {"expert": ("HIL", "OHIO-IL"), "combined": COLUMNS}
_FAMILY = {"HIL": ("HIL", "BC"), "OHIO-IL": ("OHIO", "BC"), "HRL": ("HRL", "IQL"),
           "OHIO-IQL": ("OHIO", "IQL")}




@dataclass(frozen=True)
class ExpertDataConfig:
    """Sizes of the expert-data table (from a preset)."""

    expert_episodes: int = 10
    """Episodes of the ``"expert"`` dataset (the paper: 250)."""
    episodes_per_controller: int = 10
    """Episodes per controller setting in ``"combined"`` (the paper: 200)."""
    horizon: int = HORIZON
    """Control steps per episode, in the data and at evaluation."""
    bc_steps: int = 2_000
    """BC gradient updates (HIL, OHIO-IL)."""
    iql_steps: int = 2_000
    """IQL gradient updates (OHIO-IQL, HRL's high level)."""
    low_level_steps: int = 5_000
    """Gradient updates of HRL's learned low level."""
    eval_episodes: int = 4
    """Evaluation episodes per seed."""
    hidden: int = 256
    """Width of the two hidden layers of every network."""
    data_seed: int = 0
    """Seed stream of the datasets (block ``i`` uses stream ``data_seed * 16 + i``)."""
    threads: int = 1
    """Threads of the relabelling's batched evaluation."""
    validation_episodes: int = 1
    """Validation episodes (resets from ``validation_seed(seed)``, never the evaluation's)
    per point of a learner's validation curve."""
    validation_points: int = VALIDATION_POINTS
    """Validations after the untrained one (``steps / validation_points`` apart)."""
    data: str = "scripted"
    """The experts, one of ``experiment.DATA_SOURCES`` (module docstring)."""
    sac_directory: str | None = None
    """With ``data="sac"``: the parent of the SAC experts' training folders; None for
    :func:`.sac_experts.default_directory`."""
    iql: str = "paper"
    """IQL settings, a key of ``experiment.IQL_CHOICES``."""
    relabel_starts: str = "multi"
    """OHIO's inverse, one of ``experiment.RELABEL_STARTS``."""

    def __post_init__(self) -> None:
        check_positive_fields(self, ("expert_episodes", "episodes_per_controller", "horizon",
                                     "bc_steps", "iql_steps", "low_level_steps",
                                     "eval_episodes", "hidden", "threads",
                                     "validation_episodes", "validation_points"))
        # The same choices as Table 2's.
        TableConfig(data=self.data, iql=self.iql, relabel_starts=self.relabel_starts)
        if self.horizon > HORIZON:
            raise InputError(f"horizon must be at most {HORIZON}, got {self.horizon}.")

    @property
    def network(self) -> dict[str, Any]:
        return {"hidden_dims": (self.hidden, self.hidden)}


_CHOICES = ("data", "iql", "relabel_starts")


def config_of(preset: Preset, threads: int = 1) -> ExpertDataConfig:
    """The :class:`ExpertDataConfig` of ``preset``."""
    sizes: dict[str, Any] = {k: (str(v) if k in _CHOICES else int(v))
                             for k, v in preset.sizes.items()}
    return ExpertDataConfig(**sizes, threads=threads)


class _SACExpert:
    """An online SAC expert's deterministic policy in :func:`~.collect.collect`'s protocol."""

    def __init__(self, sac: Any) -> None:
        self.sac = sac

    def reset(self, observation: np.ndarray) -> None:
        """Nothing to reset."""

    def act(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(self.sac.act(np.asarray(observation, dtype=np.float32),
                                       deterministic=True), dtype=np.float64)


def sac_expert_path(setting: str, directory: str | None = None) -> Any:
    """The finished Door SAC expert trained under ``setting`` (its ``expert.pt``)."""
    from pathlib import Path

    from .sac_experts import default_directory, run_name

    path = Path(directory or default_directory()) / run_name(TASK, setting) / "expert.pt"
    if not path.exists():
        raise InputError(
            f"{path} does not exist: train the Door expert under the {setting} OSC first "
            f"(`python -m ohio_opt.problems.robosuite.sac_experts --task Door --controller "
            f"'{setting}'`, hours on one core; the same command resumes it), or choose the "
            "scripted experts (data='scripted').")
    return path


def collect_block(setting: str, episodes: int, stream: int, horizon: int,
                  sac_directory: str | None = None, *, sac: bool = False) -> Trajectories:
    """``episodes`` Door expert episodes under ``setting``'s OSC, seed ``stream``: the
    noise-free scripted expert, or with ``sac`` the deterministic SAC expert trained under
    ``setting`` (in ``sac_directory``)."""
    if setting not in CONTROLLER_SETTINGS:
        raise InputError(f"setting must be one of {tuple(CONTROLLER_SETTINGS)}, got "
                         f"{setting!r}.")
    policy = None
    if sac:
        from .sac_experts import load_expert

        policy = _SACExpert(load_expert(sac_expert_path(setting, sac_directory)))
    env = RobosuiteEnv(TASK, CONTROLLER_SETTINGS[setting], seed=stream, horizon=horizon)
    try:
        traj = collect(env, episodes, noise=0.0, seed=stream, policy=policy)
    finally:
        env.close()
    log.info("Door expert under %s: %d episodes, success %.2f", setting, episodes,
             episode_success(traj).mean())
    return traj


def _block_stream(cfg: ExpertDataConfig, setting: str) -> int:
    return cfg.data_seed * 16 + COMBINED_SETTINGS.index(setting)


def expert_dataset(cfg: ExpertDataConfig, block: Any = collect_block) -> Trajectories:
    """The ``"expert"`` dataset: ``cfg.expert_episodes`` episodes under the original OSC.

    ``block(setting, episodes, stream, horizon)`` makes a block (default
    :func:`collect_block`; the domain passes a cached one).
    """
    traj = block("original", cfg.expert_episodes, _block_stream(cfg, "original"), cfg.horizon)
    return _label(traj, [0], [cfg.expert_episodes])


def combined_dataset(cfg: ExpertDataConfig, block: Any = collect_block) -> Trajectories:
    """The ``"combined"`` dataset: ``cfg.episodes_per_controller`` episodes per controller.

    Blocks in :data:`COMBINED_SETTINGS`' order; the field ``controller`` is the block's
    index there, ``metadata["controllers"]`` the names, ``metadata["success_per_controller"]``
    the share of episodes that opened the door.
    """
    n = cfg.episodes_per_controller
    parts = [block(s, n, _block_stream(cfg, s), cfg.horizon) for s in COMBINED_SETTINGS]
    return _label(concatenate(parts, dict(parts[0].metadata)),
                  list(range(len(parts))), [n] * len(parts),
                  [float(episode_success(p).mean()) for p in parts])


def _label(traj: Trajectories, controllers: list[int], episodes: list[int],
           success: list[float] | None = None) -> Trajectories:
    steps = int(traj.metadata["steps"])
    per_row = np.repeat(np.asarray(controllers, dtype=np.int64),
                        np.asarray(episodes) * steps)
    if len(per_row) != len(traj):
        raise InputError(f"{len(traj)} transitions for {sum(episodes)} episodes of {steps} "
                         "steps; the blocks do not add up.")
    names = [k for k in traj.fields if k != "controller"]
    meta = {**traj.metadata, "controllers": [COMBINED_SETTINGS[c] for c in controllers],
            "episodes_per_controller": episodes}
    meta.pop("controller", None)
    if success is not None:
        meta["success_per_controller"] = success
    return Trajectories(**{k: traj[k] for k in names}, controller=per_row, metadata=meta)


def learner_targets(traj: Trajectories, column: str, threads: int = 1,
                    starts: str = "multi") -> dict[str, np.ndarray]:
    """The training transitions of ``column``, actions in ``[-1, 1]`` (pose, gripper).

    HIL: the logged commands; OHIO-IL / OHIO-IQL: the commands recovered for the deployed
    (original) OSC (``starts``: the inverse's, ``experiment.RELABEL_STARTS``). HRL's
    targets are :func:`~.hrl.hrl_targets` (joint goals), not these.
    """
    if column == "HIL":
        return training_targets(traj, "IQL")
    if column in ("OHIO-IL", "OHIO-IQL"):
        return training_targets(traj, "OHIO", CONTROLLER_SETTINGS[DEPLOYED], threads=threads,
                                starts=starts)
    raise InputError(f"column must be one of {COLUMNS[:2] + COLUMNS[3:]} (HRL's targets are "
                     f"hrl.hrl_targets); got {column!r}.")


def train_bc(data: dict[str, np.ndarray], seed: int, steps: int, hidden: int = 256,
             validate: Any = None, validation_points: int = VALIDATION_POINTS) -> Any:
    """``ohio_opt.rl.BC`` (mean squared error, tanh head) on ``data``'s actions in ``[-1, 1]``.

    ``validate(bc) -> float`` is scored before training and every ``steps /
    validation_points`` updates (the curve in ``bc.validation_curve``)."""
    from ohio_opt.rl import BC, BCConfig, NetworkConfig

    config = BCConfig(seed=seed, batch_size=256, log_interval=max(1, min(1000, steps)),
                      network=NetworkConfig(hidden_dims=(hidden, hidden)))
    bc = BC(config, data["observations"].shape[1:], data["actions"].shape[1:])
    bc.fit({k: data[k] for k in ("observations", "actions", "rewards", "next_observations",
                                 "terminals", "timeouts")}, steps, progress=False,
           validate=validate,
           validate_every=(validation_interval(max(1, steps), validation_points)
                           if validate else None))
    return bc


#: Budgets. ``quick``: CI smoke (20-step episodes, one episode per block, 20 updates).
#: ``reduced``: what this shared 2-core machine affords (an episode costs 10-20 s):
#: 10 expert episodes, 10 per controller (15,000 transitions combined), 2,000 BC / IQL
#: updates (5,000 for HRL's low level), 4 evaluation episodes per seed, 3 seeds.
#: ``paper``: the paper's experts and sizes: the online SAC experts (one per controller
#: setting), 250 / 200 episodes per dataset, the research code's IQL settings and one
#: inverse start per window (as Table 2's ``sac`` preset), 100,000 updates.
PRESETS = {
    "quick": Preset("quick", {"expert_episodes": 1, "episodes_per_controller": 1,
                              "horizon": 20, "bc_steps": 20, "iql_steps": 20,
                              "low_level_steps": 20, "eval_episodes": 1, "hidden": 32,
                              "validation_episodes": 1, "validation_points": 2},
                    seeds=(0,),
                    description="smoke run: seconds per cell"),
    "reduced": Preset("reduced", {"expert_episodes": 10, "episodes_per_controller": 10,
                                  "horizon": HORIZON, "bc_steps": 2000, "iql_steps": 2000,
                                  "low_level_steps": 5000, "eval_episodes": 4,
                                  "hidden": 256, "validation_episodes": 2}, seeds=(0, 1, 2),
                      description="10 expert episodes; 10 per controller combined"),
    "paper": Preset("paper", {"data": "sac", "iql": "research", "relabel_starts": "single",
                              "expert_episodes": 250, "episodes_per_controller": 200,
                              "horizon": HORIZON, "bc_steps": 100_000,
                              "iql_steps": 100_000, "low_level_steps": 100_000,
                              "eval_episodes": 10, "hidden": 256, "validation_episodes": 3},
                    seeds=(0, 1, 2),
                    description="the paper's experts (online SAC) and dataset sizes"),
}


def _experts_key(cfg: ExpertDataConfig, settings: Sequence[str] = COMBINED_SETTINGS
                 ) -> tuple[Any, ...]:
    """What identifies the experts behind a shared artefact: nothing more for the scripted
    one; for SAC experts the sha256 of each one's weights (a retrained expert is other
    data)."""
    if cfg.data != "sac":
        return ()
    import hashlib

    return ("sac", *(hashlib.sha256(sac_expert_path(s, cfg.sac_directory).read_bytes())
                     .hexdigest()[:16] for s in settings))


class DoorExpertDomain(Domain):
    """The Door expert-data table on the runner: one cell per (dataset, learner, seed).

    Shared artefacts: each controller's block of expert episodes, the two datasets, their
    targets (the OHIO relabelling once per dataset) and the expert's reference returns.
    """

    name = "robosuite_door_expert"
    paper_table = TABLE_DOOR_EXPERT
    rows = ROWS
    columns = COLUMNS
    presets = PRESETS
    normalisation = ("robosuite Door on expert data, deployed under the original OSC; "
                     "normalised score 100 × return / the noise-free scripted expert's mean "
                     "return under the original OSC on the same evaluation resets (the "
                     "paper: its online RL agent's).")
    spread = "seeds"

    def grid(self, preset: Preset, seeds: Sequence[int]) -> list[Cell]:
        out = []
        for row in ROWS:
            for column in _ROW_COLUMNS[row]:
                family, algorithm = _FAMILY[column]
                out += [self.cell(row, column, family, algorithm, s, preset) for s in seeds]
        return out

    def normalisation_of(self, preset: str) -> str:
        """SAC experts' data are normalised by the original-controller SAC agent."""
        if self.presets.get(preset) is not None and config_of(self.presets[preset]).data == "sac":
            return ("robosuite Door on the online SAC experts' data, deployed under the "
                    "original OSC; normalised score 100 × return / the original-controller "
                    "SAC agent's deterministic mean return under the original OSC on the same "
                    "evaluation resets (as the paper).")
        return self.normalisation

    @staticmethod
    def _data_key(row: str, cfg: ExpertDataConfig) -> tuple[Any, ...]:
        return ("dataset", row, cfg.expert_episodes, cfg.episodes_per_controller,
                cfg.horizon, cfg.data_seed, *_experts_key(cfg))

    def dataset(self, row: str, context: CellContext) -> Trajectories:
        """The dataset of ``row`` at ``context``'s preset, a shared artefact of the cells."""
        if row not in ROWS:
            raise InputError(f"row must be one of {ROWS}, got {row!r}.")
        cfg = config_of(context.preset, threads=context.threads)

        def block(setting: str, episodes: int, stream: int, horizon: int) -> Trajectories:
            return context.shared(
                ("block", TASK, setting, episodes, stream, horizon,
                 *_experts_key(cfg, (setting,))),
                lambda: collect_block(setting, episodes, stream, horizon, cfg.sac_directory,
                                      sac=cfg.data == "sac"))

        make = expert_dataset if row == "expert" else combined_dataset
        return context.shared(self._data_key(row, cfg), lambda: make(cfg, block))

    def targets(self, row: str, column: str,
                context: CellContext) -> tuple[dict[str, np.ndarray], float]:
        """:func:`learner_targets` of ``row``'s dataset for ``column`` (shared) and the
        seconds they took to build (HIL, OHIO-IL and OHIO-IQL; the OHIO ones are one
        relabelling)."""
        cfg = config_of(context.preset, threads=context.threads)
        traj = self.dataset(row, context)
        target_kind = "HIL" if column == "HIL" else "OHIO"

        def build() -> tuple[dict[str, np.ndarray], float]:
            t0 = time.perf_counter()
            out = learner_targets(traj, column, threads=cfg.threads,
                                  starts=cfg.relabel_starts)
            return out, time.perf_counter() - t0

        return context.shared(  # type: ignore[no-any-return]
            (*self._data_key(row, cfg), "targets", target_kind, DEPLOYED,
             *(() if cfg.relabel_starts == "multi" else (cfg.relabel_starts,))), build)

    def run_cell(self, cell: Cell, context: CellContext) -> CellOutcome:
        cfg = config_of(context.preset, threads=context.threads)
        seeds = tuple(context.preset.seeds)
        row, column, seed = cell.dataset, cell.column, cell.seed
        traj = self.dataset(row, context)
        def reference_run(k: int) -> list[float]:
            if cfg.data == "sac":
                return sac_reference(TASK, DEPLOYED, cfg.eval_episodes, eval_seed(k),
                                     cfg.horizon, cfg.sac_directory).returns.tolist()
            return expert_reference(TASK, DEPLOYED, cfg.eval_episodes, eval_seed(k),
                                    cfg.horizon).returns.tolist()

        returns = context.shared(
            ("expert reference", TASK, DEPLOYED, seeds, cfg.eval_episodes, cfg.horizon,
             *_experts_key(cfg, (DEPLOYED,))),
            lambda: [reference_run(k) for k in seeds])
        reference = float(np.mean(returns))
        metrics: dict[str, Any] = {"dataset": dict(traj.metadata), "transitions": len(traj)}
        if column == "HRL":
            # Joint-space goals (Table 3's working HRL): no controller is inverted, so
            # the three controllers' transitions enter as they were logged.
            t0 = time.perf_counter()
            low, metrics["low_level_holdout"] = train_low_level(
                traj, HRL_GOAL, seed, cfg.low_level_steps, hidden=cfg.hidden)
            metrics["low_level_seconds"] = time.perf_counter() - t0
            targets, _ = hrl_targets(traj, HRL_GOAL, low.scale)
            policy = train_iql(targets, TASK, seed, cfg.iql_steps, {"network": cfg.network},
                               checkpoint=context.checkpoint_dir / "iql.pt",
                               validate=lambda agent: float(deploy_hrl(
                                   agent, low, TASK, cfg.validation_episodes,
                                   validation_seed(seed), cfg.horizon).mean),
                               validation_points=cfg.validation_points, settings=cfg.iql)
            result = deploy_hrl(policy, low, TASK, cfg.eval_episodes, eval_seed(seed),
                                    cfg.horizon)
        else:
            targets, metrics["targets_seconds"] = self.targets(row, column, context)
            if "residual" in targets:
                metrics["share_residual_over_1e-3"] = float(
                    np.mean(targets["residual"] > 1e-3))
                metrics["share_goal_equals_command"] = float(np.mean(np.all(
                    np.abs(targets["actions"][:, :6] - np.clip(traj.commands[:, :6], -1, 1))
                    < 1e-4, axis=1)))
            def validate(agent: Any) -> float:
                return float(deploy(agent, TASK, DEPLOYED, cfg.validation_episodes,
                                    validation_seed(seed), cfg.horizon).mean)

            if column == "OHIO-IQL":
                policy = train_iql(targets, TASK, seed, cfg.iql_steps,
                                   {"network": cfg.network},
                                   checkpoint=context.checkpoint_dir / "iql.pt",
                                   validate=validate, validation_points=cfg.validation_points,
                                   settings=cfg.iql)
            else:
                policy = train_bc(targets, seed, cfg.bc_steps, cfg.hidden, validate=validate,
                                  validation_points=cfg.validation_points)
            result = deploy(policy, TASK, DEPLOYED, cfg.eval_episodes, eval_seed(seed),
                            cfg.horizon)
        metrics["success"] = (result.info_totals("success") > 0).astype(int).tolist()
        metrics["reference_returns"] = returns
        context.log.info("%s / %s / seed %d: return %.1f (reference %.1f)", row, column, seed,
                         result.mean, reference)
        return CellOutcome(scores=result.returns, reference=reference, metrics=metrics,
                           validation_curve=policy.validation_curve, learner=True)

    def claims(self, table: ResultTable) -> list[ClaimCheck]:
        return expert_data_claims(table)


def expert_data_claims(table: ResultTable) -> list[ClaimCheck]:
    """The paper's claims about the expert-data table, checked on ``table`` and on the
    paper's numbers (three-valued, :mod:`ohio_opt.experiments.claims`).

    1. OHIO-IL > HIL on the combined data (paper 81.85 vs 29.89);
    2. OHIO-IQL ≥ OHIO-IL on the combined data (paper 91.1 vs 81.85);
    3. HIL ≥ OHIO-IL on the expert-only data (paper 57.73 vs 26.44);
    4. OHIO-IL and OHIO-IQL > a working HRL on the combined data (paper 81.85 / 91.1 vs
       64.75): HRL at least :data:`~ohio_opt.experiments.claims.WORKS_AT` (beating a
       collapsed baseline is not the paper's claim).
    """
    checks = (("combined", "OHIO-IL", "HIL", False), ("combined", "OHIO-IQL", "OHIO-IL", True),
              ("expert", "HIL", "OHIO-IL", True), ("combined", "OHIO-IL", "HRL", False),
              ("combined", "OHIO-IQL", "HRL", False))
    out = []
    for row, a, b, ties in checks:
        pa, pb = TABLE_DOOR_EXPERT[(row, a)], TABLE_DOOR_EXPERT[(row, b)]
        working = " a working" if b == "HRL" else ""
        name = (f"{a} {'≥' if ties else '>'}{working} {b} on the {row} data (paper {pa.mean} "
                f"vs {pb.mean})")

        def rule(f: Figures, row: str = row, a: str = a, b: str = b,
                 ties: bool = ties) -> Verdict | None:
            compare = at_least if ties else above
            verdict = compare(f.get(row, a), f.get(row, b))
            return verdict if b != "HRL" else all_of([verdict, works(f.get(row, b))])

        out.append(check(name, rule, table, TABLE_DOOR_EXPERT))
    return out


#: The entry point of ``ohio run robosuite_door_expert``.
DOMAIN = DoorExpertDomain()
