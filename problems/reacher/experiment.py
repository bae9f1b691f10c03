"""The paper's Table 1 on reacher: datasets, relabelling, BC per column, evaluation.

Rows are datasets and controllers: HR (hierarchical expert's data, the paper's LQR), E2E
(flat expert's data, the paper's LQR), E2E-10C and E2E-10S (flat data, the LQR's control
or state cost ×10 both when inverting and when deploying: a controller that is not the
one behind the data). Columns are how the BC targets are made: OHIO with the numerical,
analytic or regularised analytic inverse on the true model, the same three on a learned
model (``... (learned)``: the MLP ``A(x)``, ``B(x)`` of ``learned_model`` fitted on the
row's dataset with an episode split; those policies are deployed with the LQR's gains from
the same learned model, so no simulator knowledge enters the column), the Observed-State
baseline (the observed state after the window is the goal) and End-to-End (BC on the raw
low-level actions, deployed flat). Scores are raw returns over evaluation episodes, normalised as
``100 × score / expert return`` with the mean return of the row's dataset (of the
behaviour policy that produced it: the noisy scripted expert, see
``experts.HR_GOAL_NOISE``/``E2E_ACTION_NOISE``, or the SAC expert's stochastic policy).

The paper trains "IQL" on reacher; its code calls only the BC update, so BC it is here.
Two choices differ from the research code, both because BC otherwise fails on the
unbounded shoulder angle: the policies see ``(cos q, sin q, to_target, velocity)``, and
the high-level policy predicts the goal relative to the window's start state.

Experts: ``TableConfig(experts="sac")`` collects the datasets from the online SAC experts
of ``train_experts`` (the paper's: flat SAC for E2E, hierarchical SAC for HR; their actions
sampled from the stochastic policy); the default ``"scripted"`` uses the scripted experts
of ``experts`` with behaviour noise. ``cells="paper"`` runs only the cells the paper
reports (HR with the true model, the E2E rows with the learned model, Observed State and
End-to-End on HR and E2E).

``DOMAIN`` is the table on the experiment runner (``ohio run reacher --preset P``,
``ohio results table reacher``): one cell per row, column and BC seed, at the budgets of
``PRESETS`` (``quick``, ``reduced``, ``paper``), its claims checked by
:func:`reacher_claims`. Every cell trains BC, and records its validation curve: the
deployed policy's mean return on ``validation_episodes`` episodes of the seed stream
``VALIDATION_SEED_OFFSET + seed`` (never the evaluation stream nor the datasets'),
before training and every ``bc_steps / validation_points`` updates (the preset's, default
``convergence.VALIDATION_POINTS``; raw returns; steps in updates), from which the
record's ``converged`` is judged.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt import HighLevelDataset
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
from ohio_opt.experiments.claims import (
    Figures,
    Verdict,
    above,
    all_of,
    at_least,
    below,
    check,
    near,
)
from ohio_opt.experiments.convergence import VALIDATION_POINTS, validation_interval
from ohio_opt.models.reacher_lqr import ReacherLQR
from ohio_opt.problems.paper import TABLE1

from .collect import collect, episode_returns, episode_seeds, rollout
from .env import controller_state
from .experts import (
    E2E_ACTION_NOISE,
    HR_GOAL_NOISE,
    FlatController,
    HierarchicalController,
    flat_expert,
    hierarchical_expert,
)
from .features import policy_features
from .inverses import (
    GOAL_BOUNDS,
    LinearModel,
    closed_loop_residual,
    observed_state_dataset,
    reacher_inverse,
    relabel_reacher,
)
from .learned_model import LearnedModelConfig, fit_learned_model

__all__ = [
    "ROWS",
    "COLUMNS",
    "LEARNED_COLUMNS",
    "TableConfig",
    "controller_for_row",
    "policy_features",
    "goal_offsets",
    "goal_policy",
    "flat_policy",
    "train_bc",
    "evaluate_controller",
    "collect_dataset",
    "collect_datasets",
    "config_of",
    "PRESETS",
    "ReacherDomain",
    "reacher_claims",
    "DOMAIN",
    "find_expert",
    "table_cells",
]

log = logging.getLogger(__name__)

ROWS = ("HR", "E2E", "E2E-10C", "E2E-10S")
_OHIO = ("numerical", "analytic", "regularised analytic")
#: The OHIO columns on the learned model.
LEARNED_COLUMNS = tuple(f"{c} (learned)" for c in _OHIO)
#: Every column, in the table's order; the first six are OHIO's.
COLUMNS = (*_OHIO, *LEARNED_COLUMNS, "Observed State", "End-to-End")
_METHODS = ("gauss_newton", "analytic", "regularised_analytic")
_METHOD_OF_COLUMN = {**dict(zip(_OHIO, _METHODS, strict=True)),
                     **dict(zip(LEARNED_COLUMNS, _METHODS, strict=True))}
# Misspecification of the rows' controllers: (control cost factor, state cost factor).
_ROW_SCALING = {"HR": (1.0, 1.0), "E2E": (1.0, 1.0), "E2E-10C": (10.0, 1.0),
                "E2E-10S": (1.0, 10.0)}
# Evaluation episodes draw from this seed stream onward, never from the data's.
EVAL_SEED_OFFSET = 1000
# Validation episodes (the curves of training) from this one, never the evaluation's.
VALIDATION_SEED_OFFSET = 2000


@dataclass(frozen=True)
class TableConfig:
    """Sizes of one Table 1 run."""

    episodes: int = 50
    """Episodes of 1000 steps per dataset (HR and E2E each)."""
    eval_episodes: int = 30
    """Evaluation episodes per trained policy."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """BC seeds (initialisation and batches); evaluation episodes differ per seed."""
    bc_steps: int = 5_000
    """BC gradient updates per policy."""
    bc_batch_size: int = 256
    """Transitions per BC update."""
    data_seed: int = 0
    """Seed stream of the datasets."""
    rows: tuple[str, ...] = ROWS
    """Rows to run."""
    columns: tuple[str, ...] = COLUMNS
    """Columns to run (a subset of ``COLUMNS``)."""
    learned_model: LearnedModelConfig = field(
        default_factory=lambda: LearnedModelConfig(max_transitions=20_000))
    """Training of the learned model (one per dataset) behind the ``(learned)`` columns."""
    experts: str = "scripted"
    """``"scripted"`` (noisy scripted experts) or ``"sac"`` (the trained SAC experts)."""
    expert_dir: str | None = None
    """Folder of the SAC experts (``<dir>/flat``, ``<dir>/hierarchical``); None: the
    training default ``~/.cache/ohio-opt/reacher``."""
    cells: str = "all"
    """``"all"``: every row × ``columns``; ``"paper"``: only the cells the paper reports."""

    def __post_init__(self) -> None:
        for name, given, known in (("rows", self.rows, ROWS), ("columns", self.columns, COLUMNS)):
            unknown = [v for v in given if v not in known]
            if unknown:
                raise InputError(f"unknown {name} {unknown}; choose from {known}.")
        if self.experts not in ("scripted", "sac"):
            raise InputError(f"experts must be 'scripted' or 'sac', got {self.experts!r}.")
        if self.cells not in ("all", "paper"):
            raise InputError(f"cells must be 'all' or 'paper', got {self.cells!r}.")


def table_cells(cfg: TableConfig) -> list[tuple[str, str]]:
    """The ``(row, column)`` cells a run fills, in the table's order."""
    return [(r, c) for r in cfg.rows for c in COLUMNS if c in cfg.columns
            and (cfg.cells == "all" or (r, c) in TABLE1)]


def controller_for_row(row: str) -> ReacherLQR:
    """The LQR a row inverts and deploys."""
    control, state = _ROW_SCALING[row]
    return ReacherLQR().scaled(control=control, state=state)


def goal_offsets(dataset: HighLevelDataset) -> np.ndarray:
    """BC targets of a relabelled dataset: ``z - x_0`` scaled by ``GOAL_BOUNDS``, in [-1, 1].

    A goal relative to the window's start state is invariant to the shoulder's winding,
    as the task is; the research code regressed absolute goals with bounds of about 4π.
    """
    lo, hi = GOAL_BOUNDS
    offset = dataset.goals - controller_state(dataset.observations)
    return np.clip(2.0 * (offset - lo) / (hi - lo) - 1.0, -1.0, 1.0)


def train_bc(observations: Any, actions: Any, steps: int, seed: int,
             batch_size: int = 256,
             features: Callable[[np.ndarray], np.ndarray] = policy_features,
             checkpoint: str | Path | None = None, checkpoint_interval: int = 1000,
             validate: Callable[[Any], float] | None = None,
             validate_every: int | None = None) -> Any:
    """BC (mean squared error, tanh head) from observations to ``actions`` in [-1, 1].

    The network sees ``features(observations)`` (default :func:`policy_features`). With
    ``checkpoint`` the learner is saved there every ``checkpoint_interval`` updates and an
    interrupted run resumes from it (to the same result as an uninterrupted one).
    ``validate(bc) -> float`` is scored before training and every ``validate_every``
    updates (``fit``'s; the curve in ``bc.validation_curve``).
    """
    from ohio_opt.rl import BC, BCConfig

    feats = np.asarray(features(np.asarray(observations, dtype=float)), dtype=float)
    acts = np.clip(np.asarray(actions, dtype=float), -1.0, 1.0)
    n = feats.shape[0]
    data = {
        "observations": feats,
        "actions": acts,
        "rewards": np.zeros(n),
        "next_observations": feats,
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": np.zeros(n, dtype=bool),
    }
    config = BCConfig(seed=seed, batch_size=batch_size, log_interval=max(1, steps))
    bc = BC(config, observation_shape=feats.shape[1:], action_shape=acts.shape[1:])
    bc.fit(data, steps, progress=False, checkpoint_path=checkpoint,
           checkpoint_interval=min(checkpoint_interval, max(1, steps)), validate=validate,
           validate_every=validate_every)
    return bc


def evaluate_controller(controller: Any, seeds: list[int]) -> np.ndarray:
    """Returns of ``controller`` on one episode per seed."""
    return rollout(controller, seeds)["rewards"].sum(axis=1)


def goal_policy(bc: Any) -> Callable[[np.ndarray], np.ndarray]:
    """The high-level policy of a BC trained on :func:`goal_offsets`: observations -> goals."""
    lo, hi = GOAL_BOUNDS
    half, mid = (hi - lo) / 2.0, (hi + lo) / 2.0

    def policy(obs: np.ndarray) -> np.ndarray:
        out = np.asarray(bc.act(policy_features(obs), deterministic=True), dtype=float)
        return controller_state(obs) + out * half + mid

    return policy


def flat_policy(bc: Any) -> Callable[[np.ndarray], np.ndarray]:
    """The flat policy of a BC trained on raw actions."""

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.asarray(bc.act(policy_features(obs), deterministic=True), dtype=float)

    return policy


def _fit_model(traj: Any, config: LearnedModelConfig) -> tuple[Any, dict[str, float]]:
    t = time.perf_counter()
    model = fit_learned_model(traj, config)
    x = controller_state(traj.observations)
    still = float(np.mean((controller_state(traj.next_observations) - x) ** 2))
    return model, {**model.metrics, "still_mse": still, "seconds": time.perf_counter() - t}


def _family(column: str) -> str:
    if column in _METHOD_OF_COLUMN:
        return "OHIO"
    return "E2E" if column == "End-to-End" else column


def _source(row: str) -> str:
    return "HR" if row == "HR" else "E2E"


#: Budgets of Table 1. ``quick`` is a smoke run (seconds per cell, CI); ``reduced`` the
#: scripted experts at 50 episodes per dataset, every cell; ``paper`` the paper's setting
#: with the online SAC experts: 250 episodes per dataset, the cells the paper reports.
PRESETS = {
    "quick": Preset("quick", {"experts": "scripted", "episodes": 2, "eval_episodes": 2,
                              "bc_steps": 100, "bc_batch_size": 256, "cells": "all",
                              "model_epochs": 3, "model_transitions": 1000,
                              # A 1,000-step rollout costs seconds: two points (too few
                              # to judge convergence) keep the smoke run short.
                              "validation_episodes": 1, "validation_points": 2},
                    seeds=(0,), description="smoke run: seconds per cell"),
    "reduced": Preset("reduced", {"experts": "scripted", "episodes": 50, "eval_episodes": 30,
                                  "bc_steps": 5000, "bc_batch_size": 256, "cells": "all",
                                  "model_epochs": LearnedModelConfig().epochs,
                                  "model_transitions": 20_000, "validation_episodes": 5},
                      seeds=(0, 1, 2), description="scripted experts, every cell"),
    "paper": Preset("paper", {"experts": "sac", "episodes": 250, "eval_episodes": 30,
                              "bc_steps": 5000, "bc_batch_size": 256, "cells": "paper",
                              "model_epochs": LearnedModelConfig().epochs,
                              "model_transitions": 20_000, "validation_episodes": 5},
                    seeds=(0, 1, 2), description="SAC experts, the paper's cells"),
}


def config_of(preset: Preset, expert_dir: str | None = None) -> TableConfig:
    """The :class:`TableConfig` of a preset (one dataset size, BC budget, experts)."""
    return TableConfig(
        episodes=int(preset["episodes"]), eval_episodes=int(preset["eval_episodes"]),
        seeds=preset.seeds, bc_steps=int(preset["bc_steps"]),
        bc_batch_size=int(preset["bc_batch_size"]), experts=str(preset["experts"]),
        expert_dir=expert_dir, cells=str(preset["cells"]),
        learned_model=LearnedModelConfig(epochs=int(preset["model_epochs"]),
                                         max_transitions=int(preset["model_transitions"])))


class ReacherDomain(Domain):
    """Table 1 on the experiment runner: one cell per (row, column, BC seed).

    A cell collects (or loads) its row's dataset, relabels it with its column's inverse
    (or builds the Observed-State dataset), trains BC with checkpoints in the cell's folder
    and evaluates ``eval_episodes`` episodes on the seed stream ``EVAL_SEED_OFFSET + seed``.
    Datasets, learned models, relabelled datasets and the End-to-End returns (the same
    for every row on one dataset) are artefacts shared between cells. ``expert_dir``: the
    SAC experts' folder (None: the training default, else the shipped
    ``results/reacher/experts`` of a checkout).
    """

    name = "reacher"
    paper_table = TABLE1
    rows = ROWS
    columns = COLUMNS
    presets = PRESETS
    normalisation = ("Reacher (hard), BC; normalised score 100 × return / the row's dataset "
                     "return (the behaviour episodes' mean).")
    spread = "episodes"
    column_labels = {c: f"OHIO {c}" for c in _METHOD_OF_COLUMN}

    def __init__(self, expert_dir: str | None = None) -> None:
        self.expert_dir = expert_dir

    def grid(self, preset: Preset, seeds: Sequence[int]) -> list[Cell]:
        cfg = config_of(preset)
        return [self.cell(r, c, _family(c), "BC", s, preset)
                for r, c in table_cells(cfg) for s in seeds]

    def _expert_dir(self) -> str | None:
        if self.expert_dir is not None:
            return self.expert_dir
        from .train_experts import default_directory

        shipped = Path("results") / "reacher" / "experts"
        if not (Path(default_directory()) / "flat").exists() and shipped.exists():
            return str(shipped)
        return None

    def run_cell(self, cell: Cell, context: CellContext) -> CellOutcome:
        expert_dir = self._expert_dir() if context.budget["experts"] == "sac" else None
        cfg = config_of(context.preset, expert_dir)
        row, column, source = cell.dataset, cell.column, _source(cell.dataset)
        data_key = ("dataset", source, cfg.experts, cfg.episodes, cfg.data_seed,
                    str(Path(expert_dir).resolve()) if expert_dir else None)
        traj = context.shared(data_key, lambda: collect_dataset(cfg, source))
        expert_return = float(np.mean(episode_returns(traj)))
        eval_seeds = episode_seeds(cfg.eval_episodes, EVAL_SEED_OFFSET + cell.seed)
        metrics: dict[str, Any] = {"experts": dict(traj.metadata), "dataset_steps": len(traj),
                                   "dataset_return_std": float(np.std(episode_returns(traj)))}
        lqr = controller_for_row(row)
        n_val = int(context.budget.get("validation_episodes", 1))
        val_seeds = episode_seeds(n_val, VALIDATION_SEED_OFFSET + cell.seed)
        every = validation_interval(max(1, cfg.bc_steps), int(
            context.budget.get("validation_points", VALIDATION_POINTS)))
        bc_args: dict[str, Any] = dict(steps=cfg.bc_steps, seed=cell.seed,
                                       batch_size=cfg.bc_batch_size,
                                       checkpoint=context.checkpoint_dir / "bc.pt",
                                       validate_every=every)
        if column == "End-to-End":
            def flat_run() -> dict[str, Any]:
                bc = train_bc(traj.observations, traj.actions, **bc_args, validate=lambda a: float(
                    evaluate_controller(FlatController(flat_policy(a)), val_seeds).mean()))
                return {"returns": evaluate_controller(FlatController(flat_policy(bc)),
                                                       eval_seeds),
                        "curve": bc.validation_curve}

            run = context.shared((*data_key, "end-to-end", cell.seed, cfg.bc_steps,
                                  cfg.bc_batch_size, cfg.eval_episodes, "validation", n_val,
                                  every), flat_run)
            return CellOutcome(scores=run["returns"], reference=expert_return,
                               metrics=metrics, validation_curve=run["curve"], learner=True)
        model: LinearModel | None = None
        if column == "Observed State":
            ds = observed_state_dataset(traj, lqr.horizon)
        else:
            if column in LEARNED_COLUMNS:
                fitted = context.shared(
                    (*data_key, "learned-model", cfg.learned_model.epochs,
                     cfg.learned_model.max_transitions),
                    lambda: _fit_model(traj, cfg.learned_model))
                model, metrics["learned_model"] = fitted
            inv = reacher_inverse(_METHOD_OF_COLUMN[column], lqr, model=model)

            def relabelled() -> tuple[HighLevelDataset, dict[str, float]]:
                t = time.perf_counter()
                out = relabel_reacher(traj, inv)
                return out, {
                    "seconds": time.perf_counter() - t,
                    "windows": float(out.metadata["windows"]), "kept": float(len(out)),
                    "residual_mean": float(np.mean(out.residual)) if len(out) else float("nan"),
                    "closed_loop_residual_mean": float(np.mean(closed_loop_residual(
                        out, traj, lqr, model=model))) if len(out) else float("nan")}

            ds, metrics["relabel"] = context.shared(
                (*data_key, "relabelled", row, column, cfg.learned_model.epochs,
                 cfg.learned_model.max_transitions), relabelled)
        def validate(agent: Any) -> float:
            val = HierarchicalController(goal_policy(agent), lqr, model=model)
            return float(evaluate_controller(val, val_seeds).mean())

        bc = train_bc(ds.observations, goal_offsets(ds), **bc_args, validate=validate)
        ctrl = HierarchicalController(goal_policy(bc), lqr, model=model)
        returns = evaluate_controller(ctrl, eval_seeds)
        context.log.info("%s / %s / seed %d: return %.1f", row, column, cell.seed,
                         returns.mean())
        return CellOutcome(scores=returns, reference=expert_return, metrics=metrics,
                           validation_curve=bc.validation_curve, learner=True)

    def claims(self, table: ResultTable) -> list[ClaimCheck]:
        return reacher_claims(table)


#: "OHIO matches the dataset": at least this normalised score (100 = the dataset's own
#: return; the paper's HR OHIO columns score 97.1–98.2).
MATCHES_AT = 90.0
#: "Observed State ≈ 0": below this normalised score (the paper's 0.05 / 0.04).
FAILS_BELOW = 10.0


def reacher_claims(table: ResultTable) -> list[ClaimCheck]:
    """The paper's claims about Table 1, checked on ``table`` and on the paper's numbers
    (three-valued, :mod:`ohio_opt.experiments.claims`).

    1. OHIO matches the dataset on HR: every true-model OHIO column at least
       :data:`MATCHES_AT`.
    2. OHIO numerical ≈ End-to-End on E2E data (:func:`~ohio_opt.experiments.claims.near`).
    3. Observed State ≈ 0: below :data:`FAILS_BELOW` on HR and E2E.
    4. The analytic inverse is more sensitive to a misspecified controller than the
       numerical one: analytic (learned) below numerical (learned) on E2E-10C and E2E-10S.
    """
    def matches(f: Figures) -> Verdict | None:
        return all_of(at_least(f.get("HR", c), MATCHES_AT) for c in _OHIO)

    def observed(f: Figures) -> Verdict | None:
        return all_of(below(f.get(r, "Observed State", f"{r} Observed State"), FAILS_BELOW)
                      for r in ("HR", "E2E"))

    def sensitive(f: Figures) -> Verdict | None:
        return all_of(above(f.get(r, "numerical (learned)", f"{r} numerical"),
                            f.get(r, "analytic (learned)", "analytic"))
                      for r in ("E2E-10C", "E2E-10S"))

    rules: list[tuple[str, Callable[[Figures], Verdict | None]]] = [
        ("OHIO matches the dataset on HR (paper 97–98)", matches),
        ("OHIO numerical ≈ End-to-End on E2E data (paper 99.2 vs 99.3)",
         lambda f: near(f.get("E2E", "numerical (learned)", "numerical"),
                        f.get("E2E", "End-to-End"))),
        ("Observed State ≈ 0 (paper 0.05 / 0.04)", observed),
        ("The analytic inverse is more sensitive to a misspecified controller than the "
         "numerical one (paper E2E-10C 91.8 vs 95.3, E2E-10S 93.5 vs 98.4)", sensitive)]
    return [check(name, rule, table, TABLE1) for name, rule in rules]


#: The entry point of ``ohio run reacher``.
DOMAIN = ReacherDomain()


def find_expert(directory: str | Path | None, kind: str) -> tuple[Path, dict[str, Any]]:
    """The SAC expert of ``kind`` in a training folder and what it is.

    ``expert.pt`` when training finished, else the latest checkpoint (a partially trained
    expert); the dict holds ``path``, ``finished``, ``env_steps`` and ``updates``.
    """
    from .train_experts import default_directory

    folder = Path(directory or default_directory()) / kind
    if (folder / "expert.pt").exists():
        info = json.loads((folder / "expert.json").read_text())
        return folder / "expert.pt", {"path": str(folder / "expert.pt"), "finished": True,
                                      "env_steps": info["env_steps"], "updates": info["updates"]}
    if (folder / "latest").exists():
        ck = folder / (folder / "latest").read_text().strip()
        state = json.loads((ck / "state.json").read_text())
        curve = state["curve"]
        return ck / "sac.pt", {"path": str(ck / "sac.pt"), "finished": False,
                               "env_steps": int(curve[-1]["env_steps"]) if curve else 0,
                               "updates": int(curve[-1]["updates"]) if curve else 0}
    raise InputError(
        f"no trained {kind} expert in {folder}; train one with `python -m "
        f"ohio_opt.problems.reacher.train_experts --kind {kind} --steps N` (or pass its "
        "folder), or use the scripted experts.")


def collect_dataset(cfg: TableConfig, name: str) -> Any:
    """The ``"HR"`` or ``"E2E"`` dataset of ``cfg``; its metadata say what produced it."""
    if name not in ("HR", "E2E"):
        raise InputError(f"the datasets are 'HR' and 'E2E'; got {name!r}.")
    if cfg.experts == "scripted":
        if name == "HR":
            info: dict[str, Any] = {"behaviour": "scripted hierarchical expert",
                                    "goal_noise": list(HR_GOAL_NOISE)}
            ctrl: Any = hierarchical_expert(goal_noise=HR_GOAL_NOISE, seed=cfg.data_seed)
        else:
            info = {"behaviour": "scripted flat PD expert", "action_noise": E2E_ACTION_NOISE}
            ctrl = flat_expert(action_noise=E2E_ACTION_NOISE, seed=cfg.data_seed + 1)
    else:
        from .train_experts import expert_controller, load_expert

        kind = "hierarchical" if name == "HR" else "flat"
        path, meta = find_expert(cfg.expert_dir, kind)
        info = {"behaviour": f"SAC {kind} expert (stochastic actions)", **meta}
        ctrl = expert_controller(load_expert(path), kind, deterministic=False)
    return collect(ctrl, cfg.episodes, seed=cfg.data_seed + (0 if name == "HR" else 1),
                   metadata=info)


def collect_datasets(cfg: TableConfig) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The HR and E2E datasets of ``cfg.rows`` and a description of the experts behind them."""
    need = [n for n in ("HR", "E2E") if any((row == "HR") == (n == "HR") for row in cfg.rows)]
    data = {name: collect_dataset(cfg, name) for name in need}
    return data, {name: dict(data[name].metadata) for name in data}
