"""The paper's Table 4 (dynamic vehicle routing) on the experiment runner: ``ohio run
vehicle_routing``.

Rows: the eight datasets ``"<city> <policy>"`` (NYC Brooklyn and Shenzhen downtown west x
INF, DTV, PROP, DISP) at the paper's settings (4-minute steps in NYC, 3 in Shenzhen).
Columns: the behaviour policy; E2E SAC / BC / IQL / CQL, the research code's end-to-end
baseline (per-pair vehicle counts from a softplus-Gaussian, sampled at test; CQL and SAC
with its softplus scale and their own settings, ``agents.E2E_CQL_OVERRIDES`` /
``agents.E2E_SAC_OVERRIDES``; see ``agents``); E2E (shares) SAC / BC / IQL / CQL, our
end-to-end parameterisation (shares of the idle vehicles per edge), a named variant with
no figure in the paper; OHIO SAC / BC / IQL / CQL. Each cell is one
seed; its scores are the profits of the evaluation episodes (requests drawn from
``EVAL_SEED``, the same for every column of a city), normalised by the table with the
mean profit of the 6-step receding-horizon oracle ("MPC-Oracle (T = 6)", the paper's
normaliser) on the same episodes.

What a cell does (``VehicleRoutingDomain.run_cell``), once the budget's choices
(``train_step``, ``ohio_reward``, ``ohio_cql``: ``VehicleRoutingDomain.choices``) are
checked, in every cell before any work (and when the preset is looked up):

- Datasets (shared between cells through ``CellContext.shared``): the row's behaviour
  policy rolled out for the preset's ``dataset_episodes`` from ``DATA_SEED`` (the research
  code's 500 twenty-step episodes, 10,000 transitions, by default) and relabelled with the
  rebalancing LP's ``dual_lp`` inverse for OHIO. The preset's ``train_step``
  (:data:`.scenario.TRAIN_STEPS`) sets their minutes per step and those of the city SAC trains in:
  ``"evaluation"`` the city's own (the ``quick``, ``reduced`` presets'), ``"research"`` 3
  in every city as the research code trains, NYC then tested at 4 (the ``paper`` and
  ``reduced-research`` presets'). Every cell is evaluated at the city's own step.
- Offline agents (BC, IQL, CQL): ``agents.make_learner`` at the preset's width on
  ``agents.family_dataset`` (E2E: per-pair counts, each episode's last step dropped and,
  but for CQL, the all-zero rows, the research reward ``pax(t+1) - reb(t)``; CQL's counts
  in tens; E2E (shares): every row, the
  step's profit as reward; OHIO: the preset's ``ohio_reward``, ``"step"`` as E2E (shares)
  (the ``quick`` and ``reduced`` presets', whose records were made so) or ``"research"``
  as E2E (the research code's OHIO datasets; the ``paper`` preset's)), trained for the
  preset's updates with checkpoints in
  the cell's folder (as ``fit_resumable``: an interrupted cell resumes), deployed through
  the LP (OHIO), as edge flows (E2E (shares)) or as sampled per-pair counts (E2E) and
  evaluated on the evaluation episodes (``agents.agent_returns``). Before training and
  every ``updates / VALIDATION_POINTS`` updates the deployed agent's mean profit on
  ``validation_episodes`` episodes from ``VALIDATION_SEED`` (never the evaluation episodes,
  nor the datasets') is the record's ``validation_curve`` (raw profit; steps in updates),
  from which ``converged`` is judged.
- SAC learns online from scratch, one agent per city, family and seed, shared by the
  city's four rows (``agents.train_sac``; observation statistics fitted on the city's four
  behaviour datasets pooled; E2E SAC's policy acts from the first step and learns from
  the preset's ``e2e_sac_warmup`` steps on, the research code's 120 by default); its
  training profits are kept in the metrics, its
  validation curve (the same validation episodes, every ``sac_episodes /
  VALIDATION_POINTS`` episodes; steps in episodes) in the record. The behaviour cells
  train nothing (``learner`` False, no curve).
- Settings (``agents.AgentSettings``): IQL discount 0.97, temperature 3, expectile 0.9,
  batch 100, reward scale 0.01, learning rates 1e-4 / 3e-4; BC mean squared error,
  learning rate 1e-3 (E2E: Gaussian likelihood, 1e-4 on a cosine of half-period 10,000
  updates); SAC discount 0.97, reward scale 0.01, temperature 0.3. OHIO CQL is the
  preset's ``ohio_cql`` (``agents.OHIO_CQLS``): ``"research"`` (the default; the
  ``paper``, ``reduced-research`` and ``curves`` presets'), the research code's OHIO CQL
  (``agents.OHIO_CQL_OVERRIDES``: a Dirichlet over stations, min-Q weight 1, fixed
  temperature 0.3, reward scale 0.1, critic clip 200, random actions uniform on the
  simplex, the logsumexp rows of its tiled batch), or ``"ours"`` (the ``quick`` and
  ``reduced`` presets', whose records were made with it: ``agents.OURS_OHIO_CQL_OVERRIDES``,
  a tanh-Gaussian on ``2 s - 1``, min-Q weight 0.3, reward scale 0.01, the temperature
  tuned); an OHIO CQL record's budget names it (``ohio_cql``). E2E (shares) CQL keeps
  ours. The research code's E2E CQL and SAC have their own
  (``agents.E2E_CQL_OVERRIDES``: min-Q weight 5, reward scale 0.1, counts in tens, ...;
  ``agents.E2E_SAC_OVERRIDES``: discount 0.99, critic learning rate 4e-3, ...).

Presets: ``quick`` (CI: seconds per cell), ``reduced`` (width 64, 1,000 updates for BC
and IQL, 200 for CQL, 500-episode datasets, 5 evaluation episodes, SAC 20 episodes, one
seed: what two shared CPU cores afford for the whole table in about an hour),
``reduced-research`` (the same on the research code's data and OHIO CQL: ``train_step``,
``ohio_reward`` and ``ohio_cql`` ``"research"``), ``curves`` (on that data, BC and IQL for
20,000 updates and CQL for 4,000 at width 64: the validation curves that pick a budget),
``curves-cql`` (the same data, CQL for 20,000 updates: its critics' values still rise
at 10,000) and ``paper`` (width 256, 200k updates, 3 seeds, 10 evaluation episodes, SAC
3,000 episodes; for a GPU, ``--device cuda``). Every size is in the stored record.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ohio_opt.experiments import (
    Cell,
    CellContext,
    CellOutcome,
    ClaimCheck,
    FamilyAlgorithmDomain,
    Preset,
    slug,
)
from ohio_opt.experiments.claims import (
    Figures,
    Verdict,
    all_of,
    at_least,
    at_least_count,
    check,
    collapses,
    keeps_level,
)
from ohio_opt.experiments.convergence import validation_interval
from ohio_opt.problems.paper import TABLE4

from .collect import collect, evaluate_policy, node_features, relabel_dataset
from .policies import POLICIES
from .scenario import (
    CITIES,
    OHIO_CQLS,
    REWARDS,
    TRAIN_STEPS,
    load_scenario,
    train_step_minutes,
)

__all__ = ["ALGOS", "COLUMNS", "DOMAIN", "ROWS", "VehicleRoutingDomain"]

CITY_ORDER = ("nyc_brooklyn", "shenzhen_downtown_west")
ROWS: dict[str, tuple[str, str]] = {f"{c} {p}": (c, p) for c in CITY_ORDER for p in POLICIES}
ALGOS = ("SAC", "BC", "IQL", "CQL")
E2E_ALGOS = ALGOS
"""Algorithms of the research code's E2E (all four are built)."""
SHARES = "E2E (shares)"
COLUMNS = ("behaviour", *(f"E2E {a}" for a in E2E_ALGOS), *(f"{SHARES} {a}" for a in ALGOS),
           *(f"OHIO {a}" for a in ALGOS))
# Request seeds: datasets, evaluation and validation never share episodes (the example's
# streams; validation is ours).
EVAL_SEED, DATA_SEED, VALIDATION_SEED = 100, 200, 300


#: The ``AgentSettings`` choices a (family, algorithm)'s records state in their budget.
_CHOICES: dict[tuple[str, str], tuple[str, ...]] = {("OHIO", "CQL"): ("ohio_cql",)}


def _sizes(**over: Any) -> dict[str, Any]:
    base = {"dataset_episodes": 500, "eval_episodes": 5, "width": 64,
            "bc_updates": 1000, "iql_updates": 1000, "cql_updates": 200,
            "checkpoint_every": 500, "sac_episodes": 20, "sac_warmup": 100,
            "e2e_sac_warmup": 120, "validation_episodes": 2}
    base.update(over)
    return base


PRESETS = {
    "quick": Preset("quick", _sizes(dataset_episodes=2, eval_episodes=2, width=16,
                                    bc_updates=20, iql_updates=20, cql_updates=5,
                                    checkpoint_every=10, sac_episodes=2, sac_warmup=20,
                                    e2e_sac_warmup=20, validation_episodes=1,
                                    ohio_cql="ours"),
                    seeds=(0,), description="CI smoke run: seconds per cell"),
    "reduced": Preset("reduced", _sizes(ohio_cql="ours"), seeds=(0,),
                      description="width 64, 1,000 updates (CQL 200), 500-episode datasets, "
                                  "SAC 20 episodes: two shared CPU cores"),
    "reduced-research": Preset(
        "reduced-research", _sizes(ohio_reward="research", train_step="research",
                                   ohio_cql="research"), seeds=(0,),
        description="the reduced budget on the research code's data: 3-minute steps in "
                    "every city, OHIO reward pax(t+1) - reb(t)"),
    "curves": Preset(
        "curves", _sizes(bc_updates=20_000, iql_updates=20_000, cql_updates=4_000,
                         checkpoint_every=1_000, ohio_reward="research",
                         train_step="research", ohio_cql="research"), seeds=(0,),
        description="learning curves on the research code's data: width 64, BC / IQL 20k "
                    "updates, CQL 4k, one seed (the budget is where the curve flattens)"),
    "curves-cql": Preset(
        "curves-cql", _sizes(cql_updates=20_000, checkpoint_every=1_000,
                             ohio_reward="research", train_step="research",
                             ohio_cql="research"), seeds=(0,),
        description="CQL learning curves on the research code's data: width 64, 20k "
                    "updates (the critics' values still rise at 10k), one seed"),
    "paper": Preset("paper", _sizes(width=256, bc_updates=200_000, iql_updates=200_000,
                                    cql_updates=200_000, checkpoint_every=10_000,
                                    eval_episodes=10, sac_episodes=3_000,
                                    ohio_reward="research", train_step="research",
                                    ohio_cql="research"),
                    seeds=(0, 1, 2),
                    description="the paper's sizes (width 256, 200k updates, SAC 3,000 "
                                "episodes); for a GPU"),
}


class VehicleRoutingDomain(FamilyAlgorithmDomain):
    """Table 4 of the paper as a grid of cells (see the module docstring); a column reads
    ``"<family> <algorithm>"`` with the algorithm its last word (``"E2E (shares) IQL"``:
    family ``"E2E (shares)"``), the behaviour column is one cell of seed 0, and the cells
    run as ``FamilyAlgorithmDomain`` dispatches them."""

    name = "vehicle_routing"
    paper_table = TABLE4
    rows = tuple(ROWS)
    columns = COLUMNS
    presets = PRESETS
    normalisation = ("Normalised score 100 × profit / the 6-step receding-horizon oracle's "
                     "mean profit on the same evaluation episodes (MPC-Oracle T = 6).")
    spread = "seeds"
    #: :data:`.scenario.TRAIN_STEPS`, :data:`.scenario.REWARDS` (the OHIO datasets'),
    #: :data:`.scenario.OHIO_CQLS`; the first of each is the default.
    choices = {"train_step": TRAIN_STEPS, "ohio_reward": REWARDS, "ohio_cql": OHIO_CQLS}

    # ------------------------------------------------------------------ one cell
    def _reference(self, cell: Cell, context: CellContext
                   ) -> tuple[str, str, Any, int, float]:
        """The row's city, behaviour policy and scenario, the evaluation episodes and the
        oracle's mean profit on them (shared by the row's cells)."""
        city, policy = ROWS[cell.dataset]
        episodes = int(context.budget["eval_episodes"])
        sc = load_scenario(city)
        oracle = context.shared(
            ("oracle", city, episodes, EVAL_SEED, CITIES[city].step_minutes),
            lambda: [s.profit for s in evaluate_policy(sc, "oracle", episodes, EVAL_SEED)])
        return city, policy, sc, episodes, float(np.mean(oracle))

    def run_behaviour(self, cell: Cell, context: CellContext) -> CellOutcome:
        _, policy, sc, episodes, reference = self._reference(cell, context)
        stats = evaluate_policy(sc, policy, episodes, EVAL_SEED)
        return CellOutcome(scores=[s.profit for s in stats], reference=reference,
                           learner=False,
                           metrics={"served": float(np.mean(
                               [s.served / max(s.requests, 1) for s in stats]))},
                           budget={"policy": policy, "eval_episodes": episodes})

    def run_online(self, cell: Cell, context: CellContext) -> CellOutcome:
        city, _, _, episodes, reference = self._reference(cell, context)
        return self._outcome(*self._sac(cell, context, city), reference, episodes)

    def run_offline(self, cell: Cell, context: CellContext) -> CellOutcome:
        city, policy, _, episodes, reference = self._reference(cell, context)
        return self._outcome(*self._offline(cell, context, city, policy), reference,
                             episodes)

    @staticmethod
    def _outcome(scores: list[float], metrics: dict[str, Any], used: dict[str, Any],
                 reference: float, episodes: int) -> CellOutcome:
        curve = metrics.pop("validation_curve")
        return CellOutcome(scores=scores, reference=reference, metrics=metrics,
                           validation_curve=curve, learner=True,
                           budget={"eval_episodes": episodes, **used})

    # ------------------------------------------------------------------ artefacts
    def _datasets(self, context: CellContext, city: str, policy: str, relabel: bool = True
                  ) -> tuple[Any, Any]:
        """The row's dataset and, when ``relabel`` (only OHIO reads it), its relabelled
        high-level dataset (else None: the inverse is not run for the E2E families)."""
        episodes = int(context.budget["dataset_episodes"])
        minutes = train_step_minutes(city, context.budget)
        key = (city, policy, episodes, DATA_SEED, minutes)
        traj = context.shared(("dataset", *key),
                              lambda: collect(city, policy, episodes, DATA_SEED,
                                              step_minutes=minutes))
        if not relabel:
            return traj, None
        high = context.shared(("relabelled", *key),
                              lambda: relabel_dataset(traj, progress=False))
        return traj, high

    def _settings(self, context: CellContext, algo: str) -> Any:
        from ohio_opt.rl import algorithm_class

        from .agents import AgentSettings

        b = context.budget
        # An online learner counts episodes (its own budget entry), not updates.
        steps = 1 if algorithm_class(algo).trains_online else int(b[f"{algo.lower()}_updates"])
        return AgentSettings(steps=steps, hidden=int(b["width"]), device=context.device,
                             ohio_cql=self.choice(b, "ohio_cql"))

    def _offline(self, cell: Cell, context: CellContext, city: str, policy: str
                 ) -> tuple[list[float], dict[str, Any], dict[str, Any]]:
        from .agents import agent_returns, family_dataset, make_learner

        b = context.budget
        algo, kind = cell.algorithm, cell.family
        traj, high = self._datasets(context, city, policy, relabel=kind == "OHIO")
        sc = load_scenario(city)
        settings = self._settings(context, algo)
        learner = make_learner(kind, algo, sc, cell.seed, settings)
        ohio_reward = self.choice(b, "ohio_reward")
        data = family_dataset(kind, traj, high, sc, learner, ohio_reward=ohio_reward)
        steps = settings.steps_for(algo)
        n_val = int(b["validation_episodes"])
        every = validation_interval(max(1, steps))
        t0 = time.perf_counter()
        # fit_resumable's checkpointing, with the validation curve (kept in the checkpoint).
        context.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        learner.fit(data, steps,
                    checkpoint_path=context.checkpoint_dir / f"{slug(f'{kind}-{algo}')}.pt",
                    checkpoint_interval=max(1, min(int(b["checkpoint_every"]), steps)),
                    progress=False, validate_every=every,
                    validate=lambda a: float(np.mean(agent_returns(kind, a, sc, n_val,
                                                                   VALIDATION_SEED))))
        seconds = time.perf_counter() - t0
        scores = agent_returns(kind, learner, sc, int(b["eval_episodes"]), EVAL_SEED)
        used = {"family": kind, "width": settings.hidden, "updates": steps,
                "dataset_episodes": int(traj.metadata["episodes"]),
                "train_step_minutes": int(traj.metadata["step_minutes"]),
                "dataset_transitions": len(data["rewards"]), "batch_size": settings.batch_size,
                "validation_every": every, "validation_episodes": n_val}
        # The preset's learner choices that apply to this learner (AgentSettings fields).
        used.update({name: getattr(settings, name) for name in _CHOICES.get((kind, algo), ())})
        return [float(v) for v in scores], {"train_seconds": seconds,
                                            "validation_curve": learner.validation_curve}, used

    def _sac(self, cell: Cell, context: CellContext, city: str
             ) -> tuple[list[float], dict[str, Any], dict[str, Any]]:
        from ohio_opt.rl import SAC, Graph

        from .agents import agent_returns, count_edges, train_sac

        b = context.budget
        kind = cell.family
        sc = load_scenario(city)
        minutes = train_step_minutes(city, b)
        trains_in = sc if minutes == sc.settings.step_minutes else load_scenario(
            city, step_minutes=minutes)
        settings = self._settings(context, "SAC")
        episodes = int(b["sac_episodes"])
        warmup = int(b["e2e_sac_warmup"] if kind == "E2E" else b["sac_warmup"])
        n_val, every = int(b["validation_episodes"]), validation_interval(episodes)
        key = ("sac", city, kind, cell.seed, settings.hidden, episodes, warmup,
               int(b["dataset_episodes"]), minutes, "validation", n_val,
               every, VALIDATION_SEED)
        folder = context.progress_dir(key)

        def build() -> dict[str, Any]:
            features = np.concatenate([
                node_features(self._datasets(context, city, p, relabel=False)[0].observations,
                              sc.n_regions)
                for p in POLICIES])
            t0 = time.perf_counter()
            # Validated where it is deployed: the city at its evaluation step.
            sac, returns = train_sac(
                kind, trains_in, features, episodes, cell.seed, settings, warmup,
                validate_every=every,
                validate=lambda a: float(np.mean(agent_returns(kind, a, sc, n_val,
                                                               VALIDATION_SEED))))
            folder.mkdir(parents=True, exist_ok=True)
            sac.save(folder / "last.pt")
            return {"last": str(folder / "last.pt"), "returns": [float(r) for r in returns],
                    "curve": sac.validation_curve, "seconds": time.perf_counter() - t0}

        run = context.shared(key, build)
        edges = {"OHIO": None, "E2E": count_edges(sc.n_regions)}.get(kind, sc.edges)
        sac = SAC.from_checkpoint(run["last"], graph=Graph(sc.adjacency), action_edges=edges)
        scores = agent_returns(kind, sac, sc, int(b["eval_episodes"]), EVAL_SEED)
        used = {"family": kind, "width": settings.hidden, "sac_episodes": episodes,
                "sac_warmup": warmup, "env_steps": episodes * sc.settings.episode_steps,
                "train_step_minutes": minutes,
                "validation_every_episodes": every, "validation_episodes": n_val}
        return ([float(v) for v in scores],
                {"train_seconds": run["seconds"], "training_returns": run["returns"],
                 "validation_curve": run["curve"]}, used)

    # ------------------------------------------------------------------ claims
    def claims(self, table: Any) -> list[ClaimCheck]:
        """The paper's claims about Table 4, checked on ``table`` and on the paper's
        numbers (three-valued, :mod:`ohio_opt.experiments.claims`; the behaviour column is
        a fixed policy). Two are restated as what the paper's numbers show:

        1. OHIO ≥ E2E with the same algorithm in at least 29 of the 32 cells (the paper's
           Shenzhen INF BC 87.0 < 90.1, PROP BC 83.3 < 85.5 and IQL 83.6 < 86.5 are
           below: "in every cell" fails on its own numbers).
        2. The best OHIO agent of a row ≥ the row's behaviour policy in at least 7 of the
           8 rows (the paper's NYC INF: 98.1 < 98.5).
        3. E2E SAC collapses (40+ points below the city's INF behaviour policy) while
           OHIO SAC keeps that level (within 20 points), per city.
        """
        def ohio_vs_e2e(f: Figures) -> Verdict | None:
            return at_least_count(
                [at_least(f.get(r, f"OHIO {a}", f"{r} OHIO {a}"), f.get(r, f"E2E {a}", "E2E"))
                 for r in self.rows for a in ALGOS], 29)

        def best_vs_behaviour(f: Figures) -> Verdict | None:
            parts = []
            for r in self.rows:
                ohio = [g for a in ALGOS if (g := f.get(r, f"OHIO {a}", f"{r} OHIO {a}"))]
                parts.append(None if not ohio else at_least(
                    max(ohio, key=lambda g: g.mean), f.get(r, "behaviour")))
            return at_least_count(parts, 7)

        def sac(f: Figures) -> Verdict | None:
            return all_of(all_of([
                collapses(f.get(f"{c} INF", "E2E SAC", f"{c} E2E SAC"),
                          f.get(f"{c} INF", "behaviour", "INF behaviour")),
                keeps_level(f.get(f"{c} INF", "OHIO SAC", f"{c} OHIO SAC"),
                            f.get(f"{c} INF", "behaviour", "INF behaviour"))])
                for c in CITY_ORDER)

        rules = [
            ("OHIO >= E2E with the same algorithm in at least 29 of 32 cells (paper: 29 of "
             "32; Shenzhen INF BC, PROP BC and IQL below)", ohio_vs_e2e),
            ("the best OHIO agent >= the behaviour policy in at least 7 of 8 rows (paper: "
             "all but NYC INF, 98.1 vs 98.5; DISP 94.1 vs 45.8)", best_vs_behaviour),
            ("E2E SAC collapses while OHIO SAC keeps the behaviour policy's level (paper: "
             "-35.2 vs 98.0 NYC, -7.7 vs 95.5 Shenzhen; INF behaviour 98.5 / 90.9)", sac)]
        return [check(name, rule, table, self.paper_table, fixed=("behaviour",))
                for name, rule in rules]


DOMAIN = VehicleRoutingDomain()
