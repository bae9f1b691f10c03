"""The paper's Table 5 (supply chain) on the experiment runner: ``ohio run supply_chain``.

Rows (training dataset -> test configuration): 1W3S-Heur, 1W3S-MPC, 1W10S-Heur,
1W10S-MPC and the transfer row "1W10S-MPC -> CAP" (the 1W10S-MPC agents tested on
1W10S-CAP). Columns: the behaviour policy, then E2E and OHIO x SAC / BC / IQL / CQL. Each
cell is one seed; its scores are the returns of the evaluation episodes (demand paths
drawn from ``EVAL_SEED``, common to every column of a test configuration), normalised by
the table with the mean return of MPC-Oracle on the same paths.

What a cell does (``SupplyChainDomain.run_cell``):

- Datasets (shared between cells through ``CellContext.shared``): the row's behaviour
  policy (``"heuristic"``: order-up-to at the paper's Heur levels; ``"mpc"``) rolled out
  for ``ceil(transitions / T)`` episodes from ``DATA_SEED`` (the research code's 20,000
  transitions by default: 667 episodes, 20,010 transitions), relabelled with the LP's
  ``dual_lp`` inverse for OHIO.
- Offline agents (BC, IQL, CQL; shared between the rows that train on the same dataset,
  i.e. 1W10S-MPC and the transfer row): trained for the preset's updates with a
  checkpoint every ``validation_every`` updates (or more often, so that a curve has
  ``convergence.VALIDATION_POINTS`` points; resumed after an interruption), scored at each
  checkpoint on ``validation_episodes`` demand paths from ``VALIDATION_SEED`` (never the
  evaluation paths). The cell's scores are the **last** checkpoint's (what the research
  code's test script loads); the checkpoint that scored best on validation is evaluated
  on the same evaluation paths and stored beside it in the cell's metrics
  (``"selected"``). The validation curve (mean raw return per checkpoint, steps in
  updates) is in the metrics and is the record's ``validation_curve``, from which
  ``converged`` is judged.
- SAC learns online from scratch, one agent per configuration, family and seed (it serves
  the Heur and MPC rows of its configuration; the 1W10S agent also the transfer row); its
  training returns are kept in the metrics (``"training_returns"``) for the training-curve
  figure, and its validation curve (steps in episodes: the deterministic policy on the
  same validation demand paths, every ``sac_episodes / VALIDATION_POINTS`` episodes) is
  the record's ``validation_curve``. The behaviour cells train nothing (``learner``
  False, no curve).
- Networks (``agents.offline_network``): by default the research code's edge convolution
  and one per-node layer of the preset's width (budget ``"encoder": "edgeconv"``; the
  paper text's MPNN and two layers is ``"mpnn"``), for every learner, SAC included; batch
  100, reward scale 0.1, discount 0.99; IQL expectile 0.9, temperature 3, actor 1e-4 /
  critics 3e-4; CQL alpha 1 without Lagrange and SAC temperature 0.3, both with gradient
  norms clipped at ``grad_clip`` (the research code clips its SAC / CQL critics at 10;
  ``ohio_opt.rl`` clips the actor's group too); BC and IQL unclipped (the research code's
  IQL never applies its clip).
- End-to-end agents as the research code runs them, each with a named alternative in the
  budget: ``"e2e_bounds": "warehouse"`` (every shipment bounded by the warehouse's
  capacity, production by its own, unchanged on 1W10S-CAP; ``"store"``:
  ``agents.action_high(c, "store")``), deployed as the Beta mean times the bound with the
  production rounded down; ``"e2e_bc_loss": "nll"`` (E2E BC fits its Beta head by negative
  log-likelihood; ``"mse"``: squared error of its mean); ``"e2e_production": "floor"``
  (the production rounded down at deployment, the research code's ``int``; ``"round"``
  leaves it to the environment's rounding, ours). The environment's
  ``unshippable_penalty`` (the research code's 6 per unit ordered beyond the warehouse
  stock, in the paper's numbers) may be overridden by ``"unshippable_penalty"`` (e.g. 0)
  on every configuration of the cell. The defaults are the research code's, which
  produced the paper's Table 5.

Presets: ``quick`` (CI: seconds per cell), ``reduced`` (width 32, the sizes of the earlier
defaults), ``wide`` (width 256 for BC and IQL at the updates that fit a shared two-core
machine: 3,000 BC and 1,000 IQL updates, one seed; CQL and SAC at width 32), ``curves``
(the learning curves that pick a budget: width 256, BC and IQL 20,000 updates, CQL 5,000
with 10 sampled actions, validated every 2,500, one seed), ``budget`` (3 seeds at the
budgets where those curves flatten on 1W3S-MPC: BC 5,000 updates, IQL 12,500, width 256;
CQL and SAC at the reduced sizes) and ``paper`` (the research
code's sizes: width 256, 20,000 transitions, 500,000 updates, SAC 500,000 environment
steps; for a GPU, ``--device cuda``). ``wide-ours`` is ``wide`` with our first choices
(MPNN, store bounds, MSE for E2E BC, the environment's rounding of the production, no
unshippable penalty): what the stored Table 5 records ran, moved there when ``wide`` took
the research code's. Every size is in the stored record.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt.errors import InputError
from ohio_opt.evaluate import normalised_score
from ohio_opt.experiments import (
    Cell,
    CellContext,
    CellOutcome,
    ClaimCheck,
    FamilyAlgorithmDomain,
    Preset,
)
from ohio_opt.experiments.claims import (
    FAILS,
    HOLDS,
    Figures,
    Verdict,
    above,
    all_of,
    at_least,
    at_least_count,
    check,
    collapses,
    keeps_level,
)
from ohio_opt.experiments.convergence import validation_interval
from ohio_opt.problems.paper import TABLE5

from .agents import E2E_BOUNDS, E2E_PRODUCTIONS, ENCODERS
from .collect import behaviour_policy, collect, evaluate, relabel_dataset
from .config import get_config
from .controller import LPController
from .env import sample_demands

__all__ = ["ALGOS", "COLUMNS", "DOMAIN", "ROWS", "SupplyChainDomain", "dataset_episodes"]

ROWS: dict[str, tuple[str, str, str]] = {
    # row: (training configuration, behaviour policy, test configuration)
    "1W3S-Heur": ("1W3S", "heuristic", "1W3S"),
    "1W3S-MPC": ("1W3S", "mpc", "1W3S"),
    "1W10S-Heur": ("1W10S", "heuristic", "1W10S"),
    "1W10S-MPC": ("1W10S", "mpc", "1W10S"),
    "1W10S-MPC -> CAP": ("1W10S", "mpc", "1W10S-CAP"),
}
ALGOS = ("SAC", "BC", "IQL", "CQL")
COLUMNS = ("behaviour", *(f"E2E {a}" for a in ALGOS), *(f"OHIO {a}" for a in ALGOS))
# Demand seeds: datasets, validation and evaluation never share paths.
DATA_SEED, EVAL_SEED, VALIDATION_SEED = 100, 200, 300
RESEARCH_CODE_TRANSITIONS = 20_000


def dataset_episodes(transitions: int, episode_length: int = 30) -> int:
    """Whole episodes holding at least ``transitions`` transitions."""
    return max(1, math.ceil(transitions / episode_length))


def _sizes(**over: Any) -> dict[str, Any]:
    base = {"encoder": "edgeconv", "e2e_bounds": "warehouse", "e2e_bc_loss": "nll",
            "transitions": RESEARCH_CODE_TRANSITIONS, "eval_episodes": 20,
            "validation_episodes": 5, "validation_every": 500,
            "bc_width": 32, "iql_width": 32, "cql_width": 32, "sac_width": 32,
            "bc_updates": 3000, "iql_updates": 2000, "cql_updates": 800, "cql_samples": 5,
            "sac_episodes": 40, "sac_warmup": 300, "grad_clip": 10.0}
    base.update(over)
    return base


PRESETS = {
    "quick": Preset("quick", _sizes(transitions=120, eval_episodes=2, validation_episodes=2,
                                    validation_every=10, bc_width=16, iql_width=16,
                                    cql_width=16, sac_width=16, bc_updates=20, iql_updates=20,
                                    cql_updates=10, cql_samples=2, sac_episodes=2,
                                    sac_warmup=30), seeds=(0,),
                    description="CI smoke run: seconds per cell"),
    "reduced": Preset("reduced", _sizes(), seeds=(0, 1, 2),
                      description="width 32, a few thousand updates: two CPU cores"),
    "wide": Preset("wide", _sizes(bc_width=256, iql_width=256, bc_updates=3000,
                                  iql_updates=1000, validation_every=500, eval_episodes=10),
                   seeds=(0,),
                   description="the paper's width 256 for BC and IQL at the updates that fit "
                               "two CPU cores; CQL and SAC at width 32"),
    "wide-ours": Preset("wide-ours", _sizes(
        bc_width=256, iql_width=256, bc_updates=3000, iql_updates=1000, validation_every=500,
        eval_episodes=10, encoder="mpnn", e2e_bounds="store", e2e_bc_loss="mse",
        e2e_production="round", unshippable_penalty=0.0), seeds=(0,),
        description="wide with our first choices (MPNN, store bounds, MSE, no penalty): the "
                    "stored Table 5"),
    "curves": Preset("curves", _sizes(bc_width=256, iql_width=256, cql_width=256,
                                      bc_updates=20_000, iql_updates=20_000,
                                      cql_updates=5_000, cql_samples=10,
                                      validation_every=2_500, eval_episodes=10),
                     seeds=(0,),
                     description="learning curves at the research code's width 256: BC / IQL "
                                 "20k updates, CQL 5k, one seed (the budget is where the "
                                 "validation curve flattens)"),
    "budget": Preset("budget", _sizes(bc_width=256, iql_width=256, bc_updates=5_000,
                                      iql_updates=12_500, validation_every=2_500,
                                      eval_episodes=10),
                     seeds=(0, 1, 2),
                     description="3 seeds at the budgets where the width-256 curves flatten "
                                 "on 1W3S-MPC: BC 5,000 updates (flat from 2,500), IQL "
                                 "12,500; CQL and SAC at the reduced sizes (no curve yet)"),
    "paper": Preset("paper", _sizes(bc_width=256, iql_width=256, cql_width=256, sac_width=256,
                                    bc_updates=500_000, iql_updates=500_000,
                                    cql_updates=500_000, cql_samples=10,
                                    sac_episodes=16_667, sac_warmup=200,
                                    validation_every=10_000, eval_episodes=10),
                    seeds=(0, 1, 2),
                    description="the research code's sizes (10,000 x 50 updates, 20,000 "
                                "transitions, SAC 500,000 environment steps); for a GPU"),
}


#: E2E BC's losses: the Beta head's negative log-likelihood (the research code's), or the
#: squared error of its mean.
E2E_BC_LOSSES = ("nll", "mse")


class SupplyChainDomain(FamilyAlgorithmDomain):
    """Table 5 of the paper as a grid of cells (see the module docstring); the cells of a
    column run as ``FamilyAlgorithmDomain`` dispatches them."""

    name = "supply_chain"
    paper_table = TABLE5
    rows = tuple(ROWS)
    columns = COLUMNS
    presets = PRESETS
    normalisation = ("Normalised score 100 × return / MPC-Oracle's mean return on the same "
                     "evaluation demand paths (the research code's environment).")
    spread = "seeds"
    #: The end-to-end baseline's options and the graph layer (module docstring), the
    #: research code's first: ``agents.ENCODERS``, ``agents.E2E_BOUNDS``,
    #: :data:`E2E_BC_LOSSES`, ``agents.E2E_PRODUCTIONS``.
    choices = {"encoder": ENCODERS, "e2e_bounds": E2E_BOUNDS, "e2e_bc_loss": E2E_BC_LOSSES,
               "e2e_production": E2E_PRODUCTIONS}

    # ------------------------------------------------------------------ one cell
    def _evaluation(self, cell: Cell, context: CellContext) -> tuple[str, Any, Any, Any]:
        """The cell's variant, test configuration, evaluation demand paths and the
        MPC-Oracle's returns on them (shared by the row's cells)."""
        variant = str(dict(cell.options).get("variant", "research_code"))
        test_name = ROWS[cell.dataset][2]
        b = context.budget
        test = _config(test_name, variant, b)
        demand = sample_demands(test, int(b["eval_episodes"]), EVAL_SEED)
        oracle = context.shared(
            ("oracle", variant, test_name, int(b["eval_episodes"]), EVAL_SEED,
             test.unshippable_penalty),
            lambda: evaluate(test, behaviour_policy(test, "mpc_oracle"), demand=demand).returns)
        return variant, test, demand, oracle

    def run_behaviour(self, cell: Cell, context: CellContext) -> CellOutcome:
        variant, test, demand, oracle = self._evaluation(cell, context)
        behaviour = ROWS[cell.dataset][1]
        res = evaluate(test, behaviour_policy(test, behaviour), demand=demand)
        return CellOutcome(scores=res.returns.tolist(), reference=float(np.mean(oracle)),
                           violations=_violations(res), learner=False,
                           budget={"variant": variant, "policy": behaviour,
                                   "unshippable_penalty": test.unshippable_penalty})

    def run_online(self, cell: Cell, context: CellContext) -> CellOutcome:
        return self._learner_cell(cell, context, online=True)

    def run_offline(self, cell: Cell, context: CellContext) -> CellOutcome:
        return self._learner_cell(cell, context, online=False)

    def _learner_cell(self, cell: Cell, context: CellContext, online: bool) -> CellOutcome:
        variant, test, demand, oracle = self._evaluation(cell, context)
        reference = float(np.mean(oracle))
        train_name, behaviour, test_name = ROWS[cell.dataset]
        family = cell.family
        if online:
            policy_of, metrics, used = self._sac(cell, context, variant, train_name)
        else:
            policy_of, metrics, used = self._offline(cell, context, variant, train_name,
                                                     behaviour)
        res = evaluate(test, policy_of("last", test_name), demand=demand)
        if not online:
            sel = evaluate(test, policy_of("selected", test_name), demand=demand)
            metrics["selected"] = {
                "update": metrics.get("selected_update"),
                "scores": [float(v) for v in sel.returns],
                "normalised": normalised_score(sel.returns, oracle),
                "violations": _violations(sel)}
        metrics["normalised_last"] = normalised_score(res.returns, oracle)
        return CellOutcome(scores=res.returns.tolist(), reference=reference,
                           violations=_violations(res), learner=True,
                           validation_curve=metrics["validation_curve"],
                           metrics=metrics,
                           budget={"variant": variant, "family": family,
                                   "unshippable_penalty": test.unshippable_penalty, **used})

    # ------------------------------------------------------------------ training
    def _datasets(self, context: CellContext, variant: str, name: str, behaviour: str
                  ) -> tuple[Any, Any]:
        c = _config(name, variant, context.budget)
        episodes = dataset_episodes(int(context.budget["transitions"]), c.episode_length)
        key = (variant, name, behaviour, episodes, DATA_SEED, c.unshippable_penalty)
        traj = context.shared(("dataset", *key), lambda: collect(
            c, behaviour_policy(c, behaviour), episodes=episodes, seed=DATA_SEED))
        hl = context.shared(("relabelled", *key),
                            lambda: relabel_dataset(traj, LPController(c)))
        return traj, hl

    def _offline(self, cell: Cell, context: CellContext, variant: str, train_name: str,
                 behaviour: str) -> tuple[Any, dict[str, Any], dict[str, Any]]:
        from . import agents as sca

        b = context.budget
        algo, family = cell.algorithm, cell.family
        width = int(b[f"{algo.lower()}_width"])
        steps = int(b[f"{algo.lower()}_updates"])
        # At most validation_every apart, and at least VALIDATION_POINTS points.
        every = max(1, min(int(b["validation_every"]), validation_interval(max(1, steps))))
        reads = _READS.get(algo, ())
        samples = int(b["cql_samples"]) if "cql_samples" in reads else None
        clip = float(b["grad_clip"]) if "grad_clip" in reads else None
        # The graph layer (agents.offline_network) and the E2E options (module docstring);
        # the defaults are the research code's.
        encoder, bounds, bc_loss, production = _options(b)
        traj, hl = self._datasets(context, variant, train_name, behaviour)
        c = _config(train_name, variant, b)
        e2e = family == "E2E"
        e2e_used = ({"e2e_bounds": bounds,
                     **({"e2e_bc_loss": bc_loss} if "e2e_bc_loss" in reads else {}),
                     **({"e2e_production": production} if production != "floor" else {})}
                    if e2e else {})
        used = {"width": width, "updates": steps, "dataset_transitions": len(traj.rewards),
                "dataset_episodes": int(traj.metadata["episodes"]),
                "validation_every": every, "validation_episodes": int(b["validation_episodes"]),
                "grad_clip": clip, **({"cql_samples": samples} if samples else {}),
                "encoder": encoder, **e2e_used}
        key = ("offline", variant, family, algo, train_name, behaviour, len(traj.rewards),
               cell.seed, width, steps, every, int(b["validation_episodes"]), samples, clip,
               encoder, c.unshippable_penalty, *e2e_used.values())
        folder = context.progress_dir(key)

        def make() -> Any:
            return _make_offline(algo, family, train_name, variant, cell.seed, width, samples,
                                 clip, traj, device=context.device, encoder=encoder,
                                 bounds=bounds, bc_loss=bc_loss)

        def build() -> dict[str, Any]:
            learner = make()
            data = sca.e2e_dataset(traj, learner, bounds=bounds) if e2e else hl

            def deploy(agent: Any) -> Any:
                return (sca.e2e_agent(agent, c, bounds, production) if e2e
                        else sca.ohio_agent(agent, c, hl.goal_low, hl.goal_high))

            val = sample_demands(c, int(b["validation_episodes"]), VALIDATION_SEED)
            return _train_with_validation(learner, data, steps, every, folder, deploy, c, val)

        run = context.shared(key, build)
        cls = type(make())

        def policy_of(which: str, test_name: str) -> Any:
            path = Path(run["last" if which == "last" else "best"])
            agent = cls.from_checkpoint(path, graph=sca.rl_graph(c),
                                        capacity=sca.action_high(c, bounds) if e2e else None)
            if e2e:
                return sca.e2e_agent(agent, c, bounds, production)  # the training bounds
            return sca.ohio_agent(agent, _config(test_name, variant, b), hl.goal_low,
                                  hl.goal_high)

        metrics = {"train_seconds": run["seconds"], "validation_curve": run["curve"],
                   "selected_update": run["best_update"]}
        return policy_of, metrics, used

    def _sac(self, cell: Cell, context: CellContext, variant: str, train_name: str
             ) -> tuple[Any, dict[str, Any], dict[str, Any]]:
        from ohio_opt.rl import SAC

        from . import agents as sca

        b = context.budget
        c = _config(train_name, variant, b)
        encoder, bounds, _, production = _options(b)
        width, episodes = int(b["sac_width"]), int(b["sac_episodes"])
        warmup, clip = int(b["sac_warmup"]), float(b["grad_clip"])
        hierarchical = cell.family == "OHIO"
        n_val, every = int(b["validation_episodes"]), validation_interval(episodes)
        e2e_used = {} if hierarchical else {
            "e2e_bounds": bounds,
            **({"e2e_production": production} if production != "floor" else {})}
        key = ("sac", variant, cell.family, train_name, cell.seed, width, episodes, warmup, clip,
               "validation", n_val, every, VALIDATION_SEED, encoder, c.unshippable_penalty,
               *e2e_used.values())
        folder = context.progress_dir(key)
        high = sca.action_high(c, "store")  # the LP's goal bounds (OHIO)

        def deploy(agent: Any) -> Any:
            return (sca.ohio_agent(agent, c, np.zeros_like(high), high) if hierarchical
                    else sca.e2e_agent(agent, c, bounds, production))

        def build() -> dict[str, Any]:
            net = sca.offline_network(width, encoder)
            val = sample_demands(c, n_val, VALIDATION_SEED)
            t0 = time.perf_counter()
            agent, returns = sca.train_sac(
                c, hierarchical, episodes, cell.seed, net, warmup_steps=warmup, bounds=bounds,
                grad_clip_norm=clip, device=context.device, validate_every=every,
                validate=lambda a: float(np.mean(evaluate(c, deploy(a), demand=val).returns)))
            folder.mkdir(parents=True, exist_ok=True)
            agent.save(folder / "last.pt")
            return {"last": str(folder / "last.pt"), "returns": [float(r) for r in returns],
                    "curve": agent.validation_curve, "seconds": time.perf_counter() - t0}

        run = context.shared(key, build)

        def policy_of(which: str, test_name: str) -> Any:
            agent = SAC.from_checkpoint(Path(run["last"]), graph=sca.rl_graph(c))
            if not hierarchical:
                return sca.e2e_agent(agent, c, bounds, production)
            return sca.ohio_agent(agent, _config(test_name, variant, b), np.zeros_like(high),
                                  high)

        used = {"width": width, "sac_episodes": episodes, "sac_warmup": warmup,
                "env_steps": episodes * c.episode_length, "grad_clip": clip,
                "validation_every_episodes": every, "validation_episodes": n_val,
                "encoder": encoder, **e2e_used}
        return policy_of, {"train_seconds": run["seconds"], "training_returns": run["returns"],
                           "validation_curve": run["curve"]}, used

    # ------------------------------------------------------------------ claims
    def claims(self, table: Any) -> list[ClaimCheck]:
        """The paper's claims about Table 5, checked on ``table`` and on the paper's
        numbers (three-valued, :mod:`ohio_opt.experiments.claims`; the behaviour column is
        a fixed policy).

        1. OHIO ≥ E2E with the same algorithm on 1W3S in at least 5 of the 8 cells: what
           the paper shows (its OHIO BC 79.4 < 80.3 and 95.4 < 97.1, IQL 96.0 < 97.6;
           "OHIO ≥ E2E on 1W3S" in every cell fails on the paper's own numbers).
        2. E2E CQL collapses on 1W10S (40+ points below the behaviour policy), OHIO CQL
           above it.
        3. On the 1W10S-CAP transfer OHIO IQL is above E2E IQL.
        4. OHIO's deployments violate no constraint: a count, exact by construction (the
           LP's feasible set), so decided on the counts alone; the paper's tables print no
           counts (not checked there).
        5. OHIO SAC ≥ E2E SAC on the MPC rows, with OHIO SAC at the level of the MPC
           behaviour policy (within 20 points): a SAC that has collapsed is not the
           paper's (96.1 vs 95.9 and 90.7 vs 87.5 beside a behaviour of 98.4 / 96.1).
        """
        pairs = [(r, a) for r in ("1W3S-Heur", "1W3S-MPC") for a in ALGOS]

        def ohio_vs_e2e(f: Figures) -> Verdict | None:
            return at_least_count(
                [at_least(f.get(r, f"OHIO {a}", f"{r} OHIO {a}"), f.get(r, f"E2E {a}", "E2E"))
                 for r, a in pairs], 5)

        def cql(f: Figures) -> Verdict | None:
            return all_of(all_of([
                collapses(f.get(r, "E2E CQL", f"{r} E2E CQL"), f.get(r, "behaviour")),
                above(f.get(r, "OHIO CQL", "OHIO CQL"), f.get(r, "E2E CQL", "E2E CQL"))])
                for r in ("1W10S-Heur", "1W10S-MPC"))

        cap = "1W10S-MPC -> CAP"

        def violations(f: Figures) -> Verdict | None:
            if f.table is None:
                return None
            entries = [f.entry(r, c) for r in self.rows for c in COLUMNS if c.startswith("OHIO")]
            vals = [e.violations for e in entries if e is not None and e.violations is not None]
            if not vals:
                return None
            zero = all(v == 0 for v in vals)
            return Verdict(HOLDS if zero else FAILS, zero, (),
                           f"mean violations per episode over {len(vals)} OHIO entries: "
                           f"{max(vals):g} at most")

        def sac(f: Figures) -> Verdict | None:
            return all_of(all_of([
                keeps_level(f.get(r, "OHIO SAC", f"{r} OHIO SAC"), f.get(r, "behaviour")),
                at_least(f.get(r, "OHIO SAC", "OHIO SAC"), f.get(r, "E2E SAC"))])
                for r in ("1W3S-MPC", "1W10S-MPC"))

        rules = [
            ("OHIO >= E2E with the same algorithm on 1W3S in at least 5 of 8 cells (paper: 5 "
             "of 8; BC 79.4 vs 80.3 and 95.4 vs 97.1, IQL 96.0 vs 97.6 below)", ohio_vs_e2e),
            ("E2E CQL collapses on 1W10S (paper -1,220 / -1,678), OHIO CQL less so", cql),
            ("transfer: OHIO IQL > E2E IQL on 1W10S-CAP (paper 89.9 vs 45.8)",
             lambda f: above(f.get(cap, "OHIO IQL"), f.get(cap, "E2E IQL"))),
            ("zero constraint violations for OHIO", violations),
            ("OHIO SAC >= E2E SAC, OHIO SAC at the behaviour policy's level (paper 96.1 vs "
             "95.9, 90.7 vs 87.5; behaviour 98.4 / 96.1)", sac)]
        return [check(name, rule, table, self.paper_table, fixed=("behaviour",))
                for name, rule in rules]


def _options(budget: Any) -> tuple[str, str, str, str]:
    """The budget's ``(encoder, e2e_bounds, e2e_bc_loss, e2e_production)``, checked
    (:attr:`SupplyChainDomain.choices`; the research code's where the budget omits one)."""
    encoder, bounds, loss, production = (
        str(DOMAIN.choice(budget, k))
        for k in ("encoder", "e2e_bounds", "e2e_bc_loss", "e2e_production"))
    return encoder, bounds, loss, production


def _config(name: str, variant: str, budget: Any) -> Any:
    """The configuration ``name`` in ``variant``, with the budget's
    ``unshippable_penalty`` where it names one."""
    c = get_config(name, variant)
    penalty = budget.get("unshippable_penalty")
    if penalty is None:
        return c
    return replace(c, unshippable_penalty=float(penalty))


def _violations(result: Any) -> list[float] | None:
    v = result.violations
    return None if v is None else [float(x) for x in v]


#: The budget entries (and E2E options) that only some offline algorithms read.
_READS: dict[str, tuple[str, ...]] = {"BC": ("e2e_bc_loss",), "IQL": (),
                                      "CQL": ("cql_samples", "grad_clip")}


def _offline_overrides(family: str, samples: int | None, clip: float | None,
                       bc_loss: str) -> dict[str, dict[str, Any]]:
    """Each offline algorithm's config settings beyond the shared ones (network, seed,
    batch size 100, device). E2E BC: Beta x bounds, negative log-likelihood (the research
    code's) or MSE on its mean; OHIO BC: tanh output on the scaled goals, MSE."""
    e2e = family == "E2E"
    td: dict[str, Any] = dict(reward_scale=0.1, discount=0.99)
    return {
        "BC": dict(loss="nll" if e2e and bc_loss == "nll" else "mse",
                   head="beta" if e2e else "deterministic"),
        "IQL": dict(**td, head="beta" if e2e else "gaussian", actor_learning_rate=1e-4,
                    critic_learning_rate=3e-4),
        "CQL": dict(**td, num_sampled_actions=int(samples or 10), grad_clip_norm=clip),
    }


def _make_offline(algo: str, family: str, name: str, variant: str, seed: int, width: int,
                  samples: int | None, clip: float | None, traj: Any, device: str = "cpu",
                  encoder: str = "edgeconv", bounds: str = "warehouse",
                  bc_loss: str = "nll") -> Any:
    from ohio_opt.rl import make_learner

    from . import agents as sca

    if bc_loss not in E2E_BC_LOSSES:
        raise InputError(f"bc_loss must be one of {E2E_BC_LOSSES}, got {bc_loss!r}.")
    overrides = _offline_overrides(family, samples, clip, bc_loss)
    if algo not in overrides:
        raise InputError(f"unknown offline algorithm {algo!r}; choose "
                         f"{', '.join(overrides)}.")
    c = get_config(name, variant)
    e2e = family == "E2E"
    return make_learner(algo, traj.observations.shape[1:], (traj.actions.shape[1],),
                        graph=sca.rl_graph(c),
                        capacity=sca.action_high(c, bounds) if e2e else None,
                        network=sca.offline_network(width, encoder), seed=seed,
                        batch_size=100, device=device, **overrides[algo])


def _train_with_validation(learner: Any, data: Any, steps: int, every: int, folder: Path,
                           deploy: Any, config: Any, validation: np.ndarray) -> dict[str, Any]:
    """Train ``steps`` updates in chunks of ``every``; after each, save the checkpoint
    (``last.pt``) and score the deployed agent on the ``validation`` demand paths, keeping
    the best (``best.pt``). Resumes from the folder's files after an interruption."""
    folder.mkdir(parents=True, exist_ok=True)
    last, best, log = folder / "last.pt", folder / "best.pt", folder / "selection.json"
    state = (json.loads(log.read_text()) if log.exists()
             else {"curve": [], "best_update": None, "best": None, "seconds": 0.0})
    done = {int(u) for u, _ in state["curve"]}
    target = 0
    while target < steps:
        target = min(steps, target + every)
        if target in done:
            continue
        t0 = time.perf_counter()
        learner.fit(data, target, checkpoint_path=last, checkpoint_interval=every,
                    progress=False)
        state["seconds"] += time.perf_counter() - t0
        score = float(np.mean(evaluate(config, deploy(learner), demand=validation).returns))
        state["curve"].append([target, score])
        if state["best"] is None or score > state["best"]:
            learner.save(best)
            state["best"], state["best_update"] = score, target
        log.write_text(json.dumps(state))
    return {"last": str(last), "best": str(best), "curve": state["curve"],
            "best_update": state["best_update"], "seconds": state["seconds"]}


DOMAIN = SupplyChainDomain()
