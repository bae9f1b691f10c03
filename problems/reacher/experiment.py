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
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt import HighLevelDataset
from ohio_opt.errors import InputError
from ohio_opt.evaluate import normalised_score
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
    "run_table",
    "collect_datasets",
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


def policy_features(observations: Any) -> np.ndarray:
    """What the learned policies see: ``(cos q, sin q, to_target, velocity)``, ``(K, 8)``.

    The shoulder angle is unbounded (it winds up over an episode) while the task is
    periodic in it; raw angles make BC extrapolate and spin the arm.
    """
    obs = np.asarray(observations, dtype=float)
    q = obs[..., 0:2]
    return np.concatenate([np.cos(q), np.sin(q), obs[..., 2:4], obs[..., 4:6]], axis=-1)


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
             features: Callable[[np.ndarray], np.ndarray] = policy_features) -> Any:
    """BC (mean squared error, tanh head) from observations to ``actions`` in [-1, 1].

    The network sees ``features(observations)`` (default :func:`policy_features`).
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
    bc.fit(data, steps, progress=False)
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


@dataclass
class TableResult:
    """Returns per (row, column) and seed, the experts' returns and relabelling records.

    ``model_metrics`` holds, per dataset (``"HR"``, ``"E2E"``), the learned model's
    ``train_mse`` and ``validation_mse`` (per state entry, on held-out episodes), the same
    for predicting no motion (``still_mse``, a scale) and its training seconds.
    """

    scores: dict[tuple[str, str], list[np.ndarray]] = field(default_factory=dict)
    expert_returns: dict[str, np.ndarray] = field(default_factory=dict)
    relabel: dict[tuple[str, str], dict[str, float]] = field(default_factory=dict)
    dataset_sizes: dict[str, int] = field(default_factory=dict)
    model_metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    experts: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per dataset, what produced it (scripted expert and noise, or SAC checkpoint and
    training steps)."""
    seconds: float = 0.0

    def normalised(self, row: str, column: str, spread: str = "seeds") -> tuple[float, float]:
        """Mean of ``100 × return / expert return`` and its standard deviation.

        ``spread="seeds"``: over the seeds' mean returns; ``"episodes"``: over every
        evaluation episode of every seed (the paper's "± std" over seeds × episodes).
        """
        expert = float(np.mean(self.expert_returns["HR" if row == "HR" else "E2E"]))
        per_seed = [normalised_score(r, expert) for r in self.scores[(row, column)]]
        if spread == "episodes":
            every = 100.0 * np.concatenate(self.scores[(row, column)]) / expert
            return float(np.mean(per_seed)), float(np.std(every))
        return float(np.mean(per_seed)), float(np.std(per_seed))


def _fit_model(traj: Any, config: LearnedModelConfig) -> tuple[Any, dict[str, float]]:
    t = time.perf_counter()
    model = fit_learned_model(traj, config)
    x = controller_state(traj.observations)
    still = float(np.mean((controller_state(traj.next_observations) - x) ** 2))
    return model, {**model.metrics, "still_mse": still, "seconds": time.perf_counter() - t}


def run_table(config: TableConfig | None = None) -> TableResult:
    """Collect, relabel, train and evaluate every cell of Table 1 (``config.columns``)."""
    cfg = config or TableConfig()
    t0 = time.perf_counter()
    res = TableResult()
    data, res.experts = collect_datasets(cfg)
    cells = table_cells(cfg)
    used = {"HR" if row == "HR" else "E2E" for row, _ in cells}
    models: dict[str, LinearModel] = {}
    for name, traj in data.items():
        res.expert_returns[name] = episode_returns(traj)
        res.dataset_sizes[name] = len(traj)
        if name in used and any(c in LEARNED_COLUMNS and (r == "HR") == (name == "HR")
                                for r, c in cells):
            models[name], res.model_metrics[name] = _fit_model(traj, cfg.learned_model)
    flat_cache: dict[tuple[str, int], np.ndarray] = {}
    for row in cfg.rows:
        source = "HR" if row == "HR" else "E2E"
        traj = data[source]
        lqr = controller_for_row(row)
        columns = [c for r, c in cells if r == row]
        if not columns:
            continue
        datasets: dict[str, HighLevelDataset] = {}
        deploy_model: dict[str, LinearModel | None] = {}
        for column in columns:
            if column not in _METHOD_OF_COLUMN:
                continue
            model = models[source] if column in LEARNED_COLUMNS else None
            inv = reacher_inverse(_METHOD_OF_COLUMN[column], lqr, model=model)
            t = time.perf_counter()
            ds = relabel_reacher(traj, inv)
            res.relabel[(row, column)] = {
                "seconds": time.perf_counter() - t,
                "windows": float(ds.metadata["windows"]),
                "kept": float(len(ds)),
                "residual_mean": float(np.mean(ds.residual)) if len(ds) else float("nan"),
                "closed_loop_residual_mean": float(np.mean(
                    closed_loop_residual(ds, traj, lqr, model=model))) if len(ds)
                else float("nan"),
            }
            datasets[column], deploy_model[column] = ds, model
        if "Observed State" in columns:
            datasets["Observed State"] = observed_state_dataset(traj, lqr.horizon)
            deploy_model["Observed State"] = None
        for s_i, seed in enumerate(cfg.seeds):
            eval_seeds = episode_seeds(cfg.eval_episodes, EVAL_SEED_OFFSET + s_i)
            for column, ds in datasets.items():
                bc = train_bc(ds.observations, goal_offsets(ds), cfg.bc_steps, seed,
                              cfg.bc_batch_size)
                ctrl = HierarchicalController(goal_policy(bc), lqr, model=deploy_model[column])
                ret = evaluate_controller(ctrl, eval_seeds)
                res.scores.setdefault((row, column), []).append(ret)
                log.info("%s / %s / seed %d: return %.1f", row, column, seed, ret.mean())
            if "End-to-End" not in columns:
                continue
            key = (source, seed)
            if key not in flat_cache:
                bc = train_bc(traj.observations, traj.actions, cfg.bc_steps, seed,
                              cfg.bc_batch_size)
                flat_cache[key] = evaluate_controller(FlatController(flat_policy(bc)),
                                                      eval_seeds)
                log.info("%s / End-to-End / seed %d: return %.1f", source, seed,
                         flat_cache[key].mean())
            res.scores.setdefault((row, "End-to-End"), []).append(flat_cache[key])
    res.seconds = time.perf_counter() - t0
    return res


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


def collect_datasets(cfg: TableConfig) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The HR and E2E datasets of ``cfg.rows`` and a description of the experts behind them."""
    need = {"HR" if row == "HR" else "E2E" for row in cfg.rows}
    if cfg.experts == "scripted":
        info: dict[str, dict[str, Any]] = {
            "HR": {"behaviour": "scripted hierarchical expert",
                   "goal_noise": list(HR_GOAL_NOISE)},
            "E2E": {"behaviour": "scripted flat PD expert", "action_noise": E2E_ACTION_NOISE}}
        hr_ctrl: Any = hierarchical_expert(goal_noise=HR_GOAL_NOISE, seed=cfg.data_seed)
        e2e_ctrl: Any = flat_expert(action_noise=E2E_ACTION_NOISE, seed=cfg.data_seed + 1)
    else:
        from .train_experts import expert_controller, load_expert

        info, ctrls = {}, {}
        for name, kind in (("HR", "hierarchical"), ("E2E", "flat")):
            if name not in need:
                continue
            path, meta = find_expert(cfg.expert_dir, kind)
            info[name] = {"behaviour": f"SAC {kind} expert (stochastic actions)", **meta}
            ctrls[name] = expert_controller(load_expert(path), kind, deterministic=False)
        hr_ctrl, e2e_ctrl = ctrls.get("HR"), ctrls.get("E2E")
    data = {}
    if "HR" in need:
        data["HR"] = collect(hr_ctrl, cfg.episodes, seed=cfg.data_seed, metadata=info["HR"])
    if "E2E" in need:
        data["E2E"] = collect(e2e_ctrl, cfg.episodes, seed=cfg.data_seed + 1,
                              metadata=info["E2E"])
    return data, {name: info[name] for name in data}
