"""The paper's Table 1 on reacher: datasets, relabelling, BC per column, evaluation.

Rows are datasets and controllers: HR (hierarchical expert's data, the paper's LQR), E2E
(flat expert's data, the paper's LQR), E2E-10C and E2E-10S (flat data, the LQR's control
or state cost ×10 when inverting: a controller that is not the one behind the data).
Columns are how the BC targets are made: OHIO with the numerical, analytic or regularised
analytic inverse on the true model, the same three on a learned model (``... (learned)``:
the MLP ``A(x)``, ``B(x)`` of ``learned_model`` fitted on the row's dataset with an
episode split), the Observed-State baseline (the observed state after the window is the
goal) and End-to-End (BC on the raw low-level actions, deployed flat).

Deployment (``TableConfig.deploy``). ``"true"`` (the default, the research code's test,
``goal_directed/IQL_lqr.py``): every hierarchical policy is deployed with the paper's LQR
(the original costs, whatever the row) and its gains from the true model linearised at
each window's start state (the symbolic Jacobians, equal to ``mujoco.mjd_transitionFD``'s
centred differences to 1e-8, see ``tests/problems/test_reacher.py``). ``"row"`` (the
project's first Table 1): deployed with the row's own controller (×10 on the misspecified
rows) and, in the learned columns, the gains from the learned model (no simulator
knowledge in the column).

What BC learns (``TableConfig.policy_input``). ``"raw"`` (the default, the research
code's): the raw 6-d observation (unbounded shoulder angle included) to the absolute goal
scaled to [-1, 1] by the research code's bounds of its inverse
(:data:`ABSOLUTE_GOAL_BOUNDS`); End-to-End from the raw observation too. ``"features"``
(the project's first Table 1): :func:`policy_features` ``(cos q, sin q, to_target,
velocity)`` to the goal relative to the window's start state scaled by ``GOAL_BOUNDS``
(:func:`goal_offsets`), which copes with the shoulder's winding. The paper trains "IQL"
on reacher; its code calls only the BC update, so BC it is here (mean squared error on a
tanh head; the research code maximises a Gaussian likelihood).

Controller (``TableConfig.controller``). ``"given"`` (the default, the paper's): each
row inverts its stated controller, ×10 on E2E-10C and E2E-10S. ``"calibrated"``: the
row's costs, from its stated ones, are calibrated on the LQR's own logs (the HR dataset:
every action of :data:`CALIBRATION_WINDOWS` windows, :func:`calibrated_controller`), and
the row inverts (and under ``deploy="row"`` deploys) the calibrated controller; the
calibration is in the record's ``metrics["calibration"]``. Only the costs' ratios are
identifiable, which are all the gains depend on.

Normalisation (see ``normalisers``). A record's ``reference`` is the online SAC agent's
deterministic return on the cell's own 30 evaluation resets (``"agent"``, the paper's
"score / online RL performance"; with the scripted experts, the scripted expert without
behaviour noise); ``metrics["normalisers"]`` holds it beside the mean return of the
row's dataset (``"dataset"``, the behaviour's stochastic actions: the project's first
Table 1), and :func:`renormalised_table` renders a table under either.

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

from ohio_opt import HighLevelDataset, datasets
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

from .calibration import calibrate_lqr
from .collect import collect, deploy, episode_returns, episode_seeds
from .env import controller_state
from .experts import (
    E2E_ACTION_NOISE,
    HR_GOAL_NOISE,
    flat_agent,
    flat_expert,
    hierarchical_expert,
    lqr_agent,
)
from .features import policy_features, raw_observations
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
    "DEPLOY",
    "POLICY_INPUTS",
    "CONTROLLERS",
    "CALIBRATION_WINDOWS",
    "calibrated_controller",
    "ABSOLUTE_GOAL_BOUNDS",
    "goal_targets",
    "source_of_row",
    "deployed_controller",
    "renormalised_table",
    "NORMALISERS",
    "KIND_OF_SOURCE",
    "evaluate_agent",
    "agent_evaluation",
    "NORMALISATION_TEXT",
    "controller_for_row",
    "policy_features",
    "goal_offsets",
    "goal_policy",
    "flat_policy",
    "train_bc",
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
#: How the hierarchical policies are deployed; the first is the default (the module's text).
DEPLOY = ("true", "row")
#: What BC learns from and to; the first is the default (the module's text).
POLICY_INPUTS = ("raw", "features")
#: The controller a row inverts: ``"given"`` (the default, the paper's: ×10 on the
#: misspecified rows) or ``"calibrated"`` (the row's costs calibrated on the LQR's logs,
#: :func:`calibrated_controller`).
CONTROLLERS = ("given", "calibrated")
#: Windows of the hierarchical dataset the ``"calibrated"`` controller is fitted on at most
#: (evenly spaced; all when fewer).
CALIBRATION_WINDOWS = 1000
_PI, _V_A, _V_R = 4 * np.pi, 20.0, 15.0
#: The research code's bounds of the absolute goals per inverse (its ``act_limit``:
#: ``4π`` for the numerical inverse's goals, ``(4π, 4π, 4π, 20)`` for the analytic's,
#: ``15`` for the regularised analytic's); Observed State, which it has no code for, and
#: anything else take ``GOAL_BOUNDS``.
ABSOLUTE_GOAL_BOUNDS = {
    "gauss_newton": (-np.full(4, _PI), np.full(4, _PI)),
    "analytic": (-np.array([_PI, _PI, _PI, _V_A]), np.array([_PI, _PI, _PI, _V_A])),
    "regularised_analytic": (-np.full(4, _V_R), np.full(4, _V_R)),
}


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
    deploy: str = "true"
    """``"true"``: the paper's LQR with the true model's gains for every cell (the research
    code's test); ``"row"``: the row's controller, with the learned model's gains in the
    learned columns."""
    policy_input: str = "raw"
    """``"raw"``: BC from the raw observation to absolute goals (the research code's);
    ``"features"``: from :func:`policy_features` to goals relative to the window's start."""

    controller: str = "given"
    """``"given"``: each row inverts its stated controller (the paper's LQR, ×10 on
    E2E-10C / E2E-10S); ``"calibrated"``: the row's costs calibrated on the LQR's own logs
    (:func:`calibrated_controller`), which it then inverts (and deploys under
    ``deploy="row"``)."""
    calibration_windows: int = CALIBRATION_WINDOWS
    """Windows of the HR dataset the ``"calibrated"`` controller is fitted on, at most."""

    def __post_init__(self) -> None:
        for name, given, known in (("rows", self.rows, ROWS), ("columns", self.columns, COLUMNS)):
            unknown = [v for v in given if v not in known]
            if unknown:
                raise InputError(f"unknown {name} {unknown}; choose from {known}.")
        if self.experts not in ("scripted", "sac"):
            raise InputError(f"experts must be 'scripted' or 'sac', got {self.experts!r}.")
        if self.cells not in ("all", "paper"):
            raise InputError(f"cells must be 'all' or 'paper', got {self.cells!r}.")
        if self.deploy not in DEPLOY:
            raise InputError(f"deploy must be one of {DEPLOY}, got {self.deploy!r}.")
        if self.policy_input not in POLICY_INPUTS:
            raise InputError(f"policy_input must be one of {POLICY_INPUTS}, got "
                             f"{self.policy_input!r}.")
        if self.controller not in CONTROLLERS:
            raise InputError(f"controller must be one of {CONTROLLERS}, got "
                             f"{self.controller!r}.")
        if (isinstance(self.calibration_windows, bool)
                or not isinstance(self.calibration_windows, int)
                or self.calibration_windows < 1):
            raise InputError(f"calibration_windows must be a positive integer, got "
                             f"{self.calibration_windows!r}.")


def table_cells(cfg: TableConfig) -> list[tuple[str, str]]:
    """The ``(row, column)`` cells a run fills, in the table's order."""
    return [(r, c) for r in cfg.rows for c in COLUMNS if c in cfg.columns
            and (cfg.cells == "all" or (r, c) in TABLE1)]


def controller_for_row(row: str) -> ReacherLQR:
    """The LQR a row inverts and deploys."""
    control, state = _ROW_SCALING[row]
    return ReacherLQR().scaled(control=control, state=state)


def deployed_controller(row: str, deploy: str = "true") -> ReacherLQR:
    """The LQR a row's hierarchical policies are deployed with: the paper's (``"true"``)
    or the row's own (``"row"``, as it inverts with)."""
    if deploy not in DEPLOY:
        raise InputError(f"deploy must be one of {DEPLOY}, got {deploy!r}.")
    return ReacherLQR() if deploy == "true" else controller_for_row(row)


def calibrated_controller(row: str, hr_data: Any,
                          windows: int = CALIBRATION_WINDOWS) -> tuple[ReacherLQR, dict[str, Any]]:
    """The row's controller with its costs calibrated on the LQR's own logs.

    ``calibrate_lqr`` on (at most ``windows`` evenly spaced) windows of ``hr_data``, the
    hierarchical dataset: the expert's goals tracked by the paper's LQR, every action
    logged (the E2E rows' dataset is the flat expert's, not an LQR's), starting from
    :func:`controller_for_row` (×10 on E2E-10C / E2E-10S). The gains come from the true
    linearisation at each window's start, as the logging controller's did. Only the
    ratios of the costs are identifiable; their common scale stays that of the row's
    costs (it does not change the gains). Returns the controller and a summary (costs,
    relative standard deviations, rank, the unidentified direction, windows, seconds).
    """
    start = controller_for_row(row)
    t = time.perf_counter()
    lqr, result = calibrate_lqr(hr_data, start, max_windows=windows)
    return lqr, {"start": {"Q": list(start.Q), "R": list(start.R)},
                 "Q": list(lqr.Q), "R": list(lqr.R),
                 "relative_std": dict(zip(result.names, map(float, result.theta_std),
                                          strict=True)),
                 "rank": result.rank, "unidentified": list(result.unidentified),
                 "windows": len(result.goals), "converged": result.converged,
                 "cost": float(result.cost), "seconds": time.perf_counter() - t}


def _bounds(method: str | None) -> tuple[np.ndarray, np.ndarray]:
    return ABSOLUTE_GOAL_BOUNDS.get(method or "", GOAL_BOUNDS)


def goal_targets(dataset: HighLevelDataset, policy_input: str = "raw",
                 method: str | None = None) -> np.ndarray:
    """BC targets in [-1, 1] of a relabelled dataset: the absolute goal scaled by the
    research code's bounds of ``method`` (``"raw"``; :data:`ABSOLUTE_GOAL_BOUNDS`, clipped
    there), or :func:`goal_offsets` (``"features"``)."""
    if policy_input == "features":
        return goal_offsets(dataset)
    if policy_input != "raw":
        raise InputError(f"policy_input must be one of {POLICY_INPUTS}, got {policy_input!r}.")
    lo, hi = _bounds(method)
    return np.clip(datasets.scale(dataset.goals, lo, hi), -1.0, 1.0)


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
    data = {"observations": feats, "actions": acts}  # all BC reads
    config = BCConfig(seed=seed, batch_size=batch_size, log_interval=max(1, steps))
    bc = BC(config, observation_shape=feats.shape[1:], action_shape=acts.shape[1:])
    bc.fit(data, steps, progress=False, checkpoint_path=checkpoint,
           checkpoint_interval=min(checkpoint_interval, max(1, steps)), validate=validate,
           validate_every=validate_every)
    return bc


def goal_policy(bc: Any, policy_input: str = "features",
                method: str | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """The high-level policy (observations -> goals) of a BC trained on
    :func:`goal_targets` with the same ``policy_input`` and ``method`` (the default: on
    :func:`goal_offsets`)."""
    if policy_input not in POLICY_INPUTS:
        raise InputError(f"policy_input must be one of {POLICY_INPUTS}, got {policy_input!r}.")
    if policy_input == "raw":
        lo, hi = _bounds(method)

        def absolute(obs: np.ndarray) -> np.ndarray:
            out = np.asarray(bc.act(raw_observations(obs), deterministic=True), dtype=float)
            return datasets.unscale(out, lo, hi)

        return absolute
    lo, hi = GOAL_BOUNDS
    half, mid = (hi - lo) / 2.0, (hi + lo) / 2.0

    def policy(obs: np.ndarray) -> np.ndarray:
        out = np.asarray(bc.act(policy_features(obs), deterministic=True), dtype=float)
        return controller_state(obs) + out * half + mid

    return policy


def _inputs(policy_input: str) -> Callable[[np.ndarray], np.ndarray]:
    return raw_observations if policy_input == "raw" else policy_features


def flat_policy(bc: Any, policy_input: str = "features") -> Callable[[np.ndarray], np.ndarray]:
    """The flat policy of a BC trained on raw actions from ``policy_input``'s inputs
    (``"features"``: :func:`policy_features`; ``"raw"``: the observation itself)."""
    if policy_input not in POLICY_INPUTS:
        raise InputError(f"policy_input must be one of {POLICY_INPUTS}, got {policy_input!r}.")
    inputs = _inputs(policy_input)

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.asarray(bc.act(inputs(obs), deterministic=True), dtype=float)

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


def source_of_row(row: str) -> str:
    """The dataset a row is built on: ``"HR"`` for HR, ``"E2E"`` for the E2E rows."""
    if row not in ROWS:
        raise InputError(f"unknown row {row!r}; choose from {ROWS}.")
    return "HR" if row == "HR" else "E2E"


#: Budgets of Table 1. ``quick`` is a smoke run (seconds per cell, CI); ``reduced`` the
#: scripted experts at 50 episodes per dataset, every cell; ``paper`` the paper's setting
#: with the online SAC experts: 250 episodes per dataset, the cells the paper reports.
#: Each deploys and learns as the research code (``deploy`` ``"true"``, ``policy_input``
#: ``"raw"``). ``paper-s0`` is ``paper`` for BC seed 0 alone; ``paper-features`` is
#: ``paper`` with the project's first choices (``deploy`` ``"row"``, ``policy_input``
#: ``"features"``), what the stored Table 1 records ran, and ``paper-s0-features`` that
#: for seed 0: one row run both ways. ``quick-calibrated`` and ``paper-calibrated`` are
#: ``quick`` and ``paper`` with ``controller`` ``"calibrated"`` (each row inverts its costs
#: calibrated on the HR dataset's windows; run them with ``--rows E2E-10C E2E-10S`` to
#: set the misspecified rows with calibrated costs beside the paper's).
_PAPER = {"experts": "sac", "episodes": 250, "eval_episodes": 30, "bc_steps": 5000,
          "bc_batch_size": 256, "cells": "paper", "model_epochs": LearnedModelConfig().epochs,
          "model_transitions": 20_000, "validation_episodes": 5, "deploy": "true",
          "policy_input": "raw"}
_QUICK = {"experts": "scripted", "episodes": 2, "eval_episodes": 2, "bc_steps": 100,
          "bc_batch_size": 256, "cells": "all", "model_epochs": 3, "model_transitions": 1000,
          # A 1,000-step rollout costs seconds: two points (too few to judge convergence)
          # keep the smoke run short.
          "validation_episodes": 1, "validation_points": 2, "deploy": "true",
          "policy_input": "raw"}
PRESETS = {
    "quick": Preset("quick", dict(_QUICK), seeds=(0,), description="smoke run: seconds per cell"),
    "reduced": Preset("reduced", {"experts": "scripted", "episodes": 50, "eval_episodes": 30,
                                  "bc_steps": 5000, "bc_batch_size": 256, "cells": "all",
                                  "model_epochs": LearnedModelConfig().epochs,
                                  "model_transitions": 20_000, "validation_episodes": 5,
                                  "deploy": "true", "policy_input": "raw"},
                      seeds=(0, 1, 2), description="scripted experts, every cell"),
    "paper": Preset("paper", dict(_PAPER), seeds=(0, 1, 2),
                    description="SAC experts, the paper's cells"),
    "paper-s0": Preset("paper-s0", dict(_PAPER), seeds=(0,),
                       description="the paper preset, BC seed 0"),
    "paper-features": Preset(
        "paper-features", {**_PAPER, "deploy": "row", "policy_input": "features"},
        seeds=(0, 1, 2), description="the paper preset with the row's controller and "
        "policy features (the project's first choices)"),
    "quick-calibrated": Preset(
        "quick-calibrated", {**_QUICK, "controller": "calibrated"}, seeds=(0,),
        description="quick with each row's costs calibrated on the LQR's logs"),
    "paper-calibrated": Preset(
        "paper-calibrated", {**_PAPER, "controller": "calibrated",
                             "calibration_windows": CALIBRATION_WINDOWS},
        seeds=(0, 1, 2), description="the paper preset with each row's costs calibrated "
        "on the LQR's logs (the HR dataset) instead of the given ones"),
    "paper-s0-features": Preset(
        "paper-s0-features", {**_PAPER, "deploy": "row", "policy_input": "features"},
        seeds=(0,), description="paper-s0 with the row's controller and policy features"),
}


def config_of(preset: Preset, expert_dir: str | None = None) -> TableConfig:
    """The :class:`TableConfig` of a preset (one dataset size, BC budget, experts)."""
    budget = preset.budget()
    return TableConfig(
        episodes=int(preset["episodes"]), eval_episodes=int(preset["eval_episodes"]),
        seeds=preset.seeds, bc_steps=int(preset["bc_steps"]),
        bc_batch_size=int(preset["bc_batch_size"]), experts=str(preset["experts"]),
        expert_dir=expert_dir, cells=str(preset["cells"]),
        learned_model=LearnedModelConfig(epochs=int(preset["model_epochs"]),
                                         max_transitions=int(preset["model_transitions"])),
        deploy=str(budget.get("deploy", DEPLOY[0])),
        policy_input=str(budget.get("policy_input", POLICY_INPUTS[0])),
        controller=str(budget.get("controller", CONTROLLERS[0])),
        calibration_windows=int(budget.get("calibration_windows", CALIBRATION_WINDOWS)))


#: The normalisers of a Table 1 record (its ``metrics["normalisers"]``); the first is the
#: default: ``"agent"`` (the online SAC agent's deterministic return, the paper's) and
#: ``"dataset"`` (the mean return of the row's dataset: the project's first Table 1).
NORMALISERS = ("agent", "dataset")
#: The SAC expert behind each dataset.
KIND_OF_SOURCE = {"HR": "hierarchical", "E2E": "flat"}


def evaluate_agent(expert: Any, kind: str, seeds: Sequence[int]) -> np.ndarray:
    """Returns of a SAC expert (``load_expert``'s) acting deterministically, one per seed."""
    from .train_experts import expert_agent

    return deploy(expert_agent(expert, kind, deterministic=True), seeds).returns


def agent_evaluation(cfg: TableConfig, source: str, seeds: list[int]) -> dict[str, Any]:
    """The normaliser's episodes: the agent behind dataset ``source`` on ``seeds``.

    With SAC experts, the trained agent acting deterministically (:func:`evaluate_agent`);
    with the scripted ones, the scripted expert without its behaviour noise.
    ``{"agent", "returns", "mean"}``.
    """
    if cfg.experts == "sac":
        from .train_experts import load_expert

        kind = KIND_OF_SOURCE[source]
        path, _ = find_expert(cfg.expert_dir, kind)
        returns = evaluate_agent(load_expert(path), kind, seeds)
        what = f"SAC {kind} expert, deterministic ({path})"
    else:
        ctrl: Any = hierarchical_expert() if source == "HR" else flat_expert()
        returns = deploy(ctrl, seeds).returns
        what = "scripted " + ("hierarchical" if source == "HR" else "flat") + \
            " expert without behaviour noise"
    return {"agent": what, "returns": [float(r) for r in returns],
            "mean": float(np.mean(returns))}


class ReacherDomain(Domain):
    """Table 1 on the experiment runner: one cell per (row, column, BC seed).

    A cell collects (or loads) its row's dataset, relabels it with its column's inverse
    (or builds the Observed-State dataset), trains BC with checkpoints in the cell's folder
    and evaluates ``eval_episodes`` episodes on the seed stream ``EVAL_SEED_OFFSET + seed``.
    Datasets, learned models, relabelled datasets, the agent's evaluation and the
    End-to-End returns (the same for every row on one dataset) are artefacts shared
    between cells. ``expert_dir``: the SAC experts' folder (None: the training default,
    else the shipped ``results/reacher/experts`` of a checkout). ``normaliser``: what a
    new record's ``reference`` is, ``"agent"`` (the default) or ``"dataset"`` (see
    :mod:`~ohio_opt.problems.reacher.normalisers`; a record holds both in
    ``metrics["normalisers"]``). The views ``agent`` and ``dataset`` render the table under
    either, whatever its records' references.
    """

    name = "reacher"
    paper_table = TABLE1
    rows = ROWS
    columns = COLUMNS
    presets = PRESETS
    spread = "episodes"
    column_labels = {c: f"OHIO {c}" for c in _METHOD_OF_COLUMN}

    def __init__(self, expert_dir: str | None = None, normaliser: str = "agent") -> None:
        if normaliser not in NORMALISERS:
            raise InputError(f"normaliser must be one of {NORMALISERS}, got {normaliser!r}.")
        self.expert_dir = expert_dir
        self.normaliser = normaliser
        self.normalisation = NORMALISATION_TEXT[normaliser]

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
        row, column, source = cell.dataset, cell.column, source_of_row(cell.dataset)
        def key_of(name: str) -> tuple[Any, ...]:
            return ("dataset", name, cfg.experts, cfg.episodes, cfg.data_seed,
                    str(Path(expert_dir).resolve()) if expert_dir else None)

        data_key = key_of(source)
        traj = context.shared(data_key, lambda: collect_dataset(cfg, source))
        eval_seeds = episode_seeds(cfg.eval_episodes, EVAL_SEED_OFFSET + cell.seed)
        agent = context.shared((*data_key, "agent-return", EVAL_SEED_OFFSET + cell.seed,
                                cfg.eval_episodes),
                               lambda: agent_evaluation(cfg, source, eval_seeds))
        normalisers = {"agent": float(agent["mean"]),
                       "dataset": float(np.mean(episode_returns(traj)))}
        metrics: dict[str, Any] = {"experts": dict(traj.metadata), "dataset_steps": len(traj),
                                   "dataset_return_std": float(np.std(episode_returns(traj))),
                                   "normalisers": normalisers, "agent": agent}
        reference = normalisers[self.normaliser]
        lqr = controller_for_row(row)
        if cfg.controller == "calibrated":
            # The LQR's own logs are the hierarchical dataset's (the E2E rows' data are the
            # flat expert's): the row's costs are calibrated there, from the row's own.
            hr_key = key_of("HR")
            hr = context.shared(hr_key, lambda: collect_dataset(cfg, "HR"))
            lqr, metrics["calibration"] = context.shared(
                (*hr_key, "calibrated-controller", row, cfg.calibration_windows),
                lambda: calibrated_controller(row, hr, cfg.calibration_windows))
        n_val = int(context.budget.get("validation_episodes", 1))
        val_seeds = episode_seeds(n_val, VALIDATION_SEED_OFFSET + cell.seed)
        every = validation_interval(max(1, cfg.bc_steps), int(
            context.budget.get("validation_points", VALIDATION_POINTS)))
        inputs = _inputs(cfg.policy_input)
        bc_args: dict[str, Any] = dict(steps=cfg.bc_steps, seed=cell.seed,
                                       batch_size=cfg.bc_batch_size, features=inputs,
                                       checkpoint=context.checkpoint_dir / "bc.pt",
                                       validate_every=every)
        if column == "End-to-End":
            def flat_run() -> dict[str, Any]:
                def deployed(agent: Any) -> Any:
                    return flat_agent(flat_policy(agent, cfg.policy_input))

                bc = train_bc(traj.observations, traj.actions, **bc_args, validate=lambda a: float(
                    deploy(deployed(a), val_seeds).mean))
                return {"returns": deploy(deployed(bc), eval_seeds).returns,
                        "curve": bc.validation_curve}

            run = context.shared((*data_key, "end-to-end", cell.seed, cfg.bc_steps,
                                  cfg.bc_batch_size, cfg.eval_episodes, "validation", n_val,
                                  every, cfg.policy_input), flat_run)
            return CellOutcome(scores=run["returns"], reference=reference,
                               metrics=metrics, validation_curve=run["curve"], learner=True)
        model: LinearModel | None = None
        method = _METHOD_OF_COLUMN.get(column)
        if column == "Observed State":
            ds = observed_state_dataset(traj, lqr.horizon)
        else:
            if method is None:
                raise InputError(f"column {column!r} has no inverse method; the columns "
                                 f"with one are {sorted(_METHOD_OF_COLUMN)}.")
            if column in LEARNED_COLUMNS:
                fitted = context.shared(
                    (*data_key, "learned-model", cfg.learned_model.epochs,
                     cfg.learned_model.max_transitions),
                    lambda: _fit_model(traj, cfg.learned_model))
                model, metrics["learned_model"] = fitted
            inv = reacher_inverse(method, lqr, model=model)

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
                (*data_key, "relabelled", row, column, cfg.controller, cfg.learned_model.epochs,
                 cfg.learned_model.max_transitions), relabelled)
        # Under deploy="row" the row's controller is deployed: the calibrated one if so.
        deploy_lqr = deployed_controller(row) if cfg.deploy == "true" else lqr
        deploy_model = model if cfg.deploy == "row" else None

        def deployed(agent: Any) -> Any:
            return lqr_agent(goal_policy(agent, cfg.policy_input, method), deploy_lqr,
                             model=deploy_model)

        def validate(agent: Any) -> float:
            return float(deploy(deployed(agent), val_seeds).mean)

        bc = train_bc(ds.observations, goal_targets(ds, cfg.policy_input, method), **bc_args,
                      validate=validate)
        returns = deploy(deployed(bc), eval_seeds).returns
        context.log.info("%s / %s / seed %d: return %.1f", row, column, cell.seed,
                         returns.mean())
        return CellOutcome(scores=returns, reference=reference, metrics=metrics,
                           validation_curve=bc.validation_curve, learner=True)

    def views(self) -> dict[str, Callable[[ResultTable], str]]:
        """``agent`` and ``dataset``: the table under that normaliser
        (:func:`renormalised_table`)."""
        from ohio_opt.experiments import render_markdown

        def view(name: str) -> Callable[[ResultTable], str]:
            return lambda table: render_markdown(renormalised_table(table, name))

        return {name: view(name) for name in NORMALISERS}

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


#: The line above a rendered table, per normaliser.
_OBSERVED_STATE_NOTE = (" Observed State (the goal is the state observed 5 steps later) is "
                        "ours: the research code has no implementation of it, so the "
                        "paper's ≈ 0 has no code to trace it to.")
NORMALISATION_TEXT = {
    "agent": ("Reacher (hard), BC; normalised score 100 × return / the online SAC agent's "
              "deterministic return on the same 30 evaluation resets (the paper's "
              "normaliser)." + _OBSERVED_STATE_NOTE),
    "dataset": ("Reacher (hard), BC; normalised score 100 × return / the row's dataset "
                "return (the behaviour episodes' mean, stochastic actions)."
                + _OBSERVED_STATE_NOTE),
}


def renormalised_table(table: ResultTable, normaliser: str) -> ResultTable:
    """``table`` rebuilt from its records with each record's ``reference`` replaced by
    its ``metrics["normalisers"][normaliser]`` (scores, seeds and claims recomputed)."""
    import dataclasses

    from ohio_opt.experiments import Store, build_table

    if normaliser not in NORMALISERS:
        raise InputError(f"normaliser must be one of {NORMALISERS}, got {normaliser!r}.")
    records = []
    for entry in table.entries.values():
        for rec in entry.records:
            values = rec.outcome.metrics.get("normalisers")
            if not isinstance(values, dict) or normaliser not in values:
                raise InputError(
                    f"the record {rec.cell.id} has no {normaliser!r} normaliser (its metrics "
                    "lack 'normalisers'); records of the SAC experts get them from `python -m "
                    "ohio_opt.problems.reacher.normalisers --apply results`.")
            records.append(dataclasses.replace(rec, outcome=dataclasses.replace(
                rec.outcome, reference=float(values[normaliser]))))

    class _Held(Store):
        def records(self, domain: str, preset: str | None = None) -> list[Any]:
            return [r for r in records if r.cell.domain == domain
                    and (preset is None or r.cell.preset == preset)]

    return build_table(ReacherDomain(normaliser=normaliser), _Held(), table.preset)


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
        from .train_experts import expert_agent, load_expert

        kind = "hierarchical" if name == "HR" else "flat"
        path, meta = find_expert(cfg.expert_dir, kind)
        info = {"behaviour": f"SAC {kind} expert (stochastic actions)", **meta}
        ctrl = expert_agent(load_expert(path), kind, deterministic=False)
    return collect(ctrl, cfg.episodes, seed=cfg.data_seed + (0 if name == "HR" else 1),
                   metadata=info)


def collect_datasets(cfg: TableConfig) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The HR and E2E datasets of ``cfg.rows`` and a description of the experts behind them."""
    need = [n for n in ("HR", "E2E") if any((row == "HR") == (n == "HR") for row in cfg.rows)]
    data = {name: collect_dataset(cfg, name) for name in need}
    return data, {name: dict(data[name].metadata) for name in data}
