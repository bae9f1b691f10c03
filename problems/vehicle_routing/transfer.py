"""The paper's fine-tuning figure (NYC-trained OHIO CQL fine-tuned online on Shenzhen with
SAC) on the experiment runner: ``ohio run vehicle_routing_transfer``.

Rows: the behaviour policy of both cities' datasets (``"INF"``, ``"DTV"``, ``"PROP"``,
``"DISP"``). Columns:

- ``"behaviour"``: the row's policy on Shenzhen (one cell, seed 0);
- ``"zero-shot"``: the OHIO CQL agent trained offline on the NYC dataset of the row's
  policy, copied into an OHIO SAC agent on Shenzhen (``SAC.initialize_from``: the GCN and
  per-node MLPs share weights over stations and the observation statistics are per
  feature, or none for the research OHIO CQL's raw inputs, so only the graph changes),
  deployed there as it is;
- ``"fine-tuned"``: that SAC agent after ``online_episodes`` online episodes on Shenzhen
  (``SAC.train_online(..., offline_dataset=...)`` with the Shenzhen dataset of the same
  policy: the critics learn alone for the first ``critic_episodes`` episodes and the
  offline share of each batch falls from 0.5 to 0 over the run).

Every cell's scores are the profits of the deterministic policy on the Shenzhen
evaluation episodes (requests from ``EVAL_SEED``), normalised by the table with the mean
profit of the 6-step oracle on the same episodes, as in Table 4. A ``fine-tuned`` cell
also keeps the learning curve in its metrics, normalised the same way:
``eval_episodes_done`` / ``eval_scores`` (the deterministic policy's mean score after that
many online episodes, every ``eval_every`` episodes, 0 = zero-shot, and at the end),
``training_scores`` (each stochastic training episode), ``zero_shot``, ``behaviour`` and
``critic_only_episodes``.

Validation (never the evaluation episodes): the ``zero-shot`` cell's curve is the CQL
pretraining's, its deployed agent's mean profit on ``validation_episodes`` NYC episodes
from ``VALIDATION_SEED`` before training and every ``cql_updates / VALIDATION_POINTS``
updates; the ``fine-tuned`` cell's is the fine-tuning's, the same on Shenzhen every
``online_episodes / VALIDATION_POINTS`` episodes (steps in episodes). Both are the
record's ``validation_curve`` (raw profit), from which ``converged`` is judged; the
behaviour cells train nothing (``learner`` False).

The CQL pretraining is shared by a seed's two agent cells (``CellContext.shared``) and
checkpointed every ``checkpoint_every`` updates in the shared cache, so an interrupted run
resumes it; the online fine-tuning restarts with its cell.

A cell's options override the preset's sizes of the same name (``online_episodes``,
``critic_episodes``, ``eval_every``, ``num_envs``, ...): :meth:`TransferDomain.transfer_cells`
builds such cells (the repository's vehicle-routing example uses it for ``--transfer``), and
they are stored apart from the preset's own.

The OHIO CQL pretrained is the preset's ``ohio_cql`` (``scenario.OHIO_CQLS``):
``"research"`` (the default, the ``paper`` and ``reduced-research`` presets'), the research
code's OHIO CQL (``agents.OHIO_CQL_OVERRIDES``, a Dirichlet over stations), or ``"ours"``
(the ``quick`` and ``reduced`` presets', whose records were made with it: a tanh-Gaussian);
the SAC that is fine-tuned has the pretrained CQL's head, and the agent cells' budget
names the choice.

Presets: ``quick`` (CI, seconds), ``reduced`` (width 64, CQL 200 updates, 500-episode
datasets, 10 evaluation episodes, 30 online episodes of which 6 critic-only, evaluated
every 10), ``reduced-research`` (``reduced`` pretrained on the research code's data) and
``paper`` (width 256, 200k CQL updates, 3,000 online episodes of which 200 critic-only,
evaluated every 50, 3 seeds; for a GPU); ``paper`` and ``reduced-research`` pretrain on
the NYC dataset at 3-minute steps as the research code collects it (``train_step``
``"research"``, :data:`.scenario.TRAIN_STEPS`), the others at NYC's own 4. ``num_envs``
(default 1, the paper's one-environment loop) runs that many episodes side by side
(``agents.make_vector_env``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ohio_opt.errors import InputError
from ohio_opt.experiments import (
    Cell,
    CellContext,
    CellOutcome,
    ClaimCheck,
    Domain,
    Options,
    Preset,
)
from ohio_opt.experiments.claims import Figures, Verdict, above, all_of, at_least, check
from ohio_opt.experiments.convergence import validation_interval

from .collect import SEED_STRIDE, collect, evaluate_policy, relabel_dataset
from .policies import POLICIES
from .scenario import CITIES, OHIO_CQLS, load_scenario, train_step_minutes

__all__ = ["COLUMNS", "DOMAIN", "SOURCE", "TARGET", "TransferDomain"]

SOURCE, TARGET = "nyc_brooklyn", "shenzhen_downtown_west"
COLUMNS = ("behaviour", "zero-shot", "fine-tuned")
# The Table 4 domain's request streams: datasets, evaluation and validation never share
# episodes.
EVAL_SEED, DATA_SEED, VALIDATION_SEED = 100, 200, 300
_OVERRIDABLE = ("dataset_episodes", "eval_episodes", "width", "cql_updates",
                "checkpoint_every", "online_episodes", "critic_episodes", "eval_every",
                "num_envs", "validation_episodes")


def _sizes(**over: Any) -> dict[str, Any]:
    base = {"dataset_episodes": 500, "eval_episodes": 10, "width": 64, "cql_updates": 200,
            "checkpoint_every": 500, "online_episodes": 30, "critic_episodes": 6,
            "eval_every": 10, "num_envs": 1, "validation_episodes": 3}
    base.update(over)
    return base


PRESETS = {
    "quick": Preset("quick", _sizes(dataset_episodes=2, eval_episodes=2, width=16,
                                    cql_updates=5, checkpoint_every=5, online_episodes=2,
                                    critic_episodes=1, eval_every=1, validation_episodes=1,
                                    ohio_cql="ours"),
                    seeds=(0,), description="CI smoke run: seconds per cell"),
    "reduced": Preset("reduced", _sizes(ohio_cql="ours"), seeds=(0,),
                      description="width 64, CQL 200 updates, 500-episode datasets, 30 "
                                  "online episodes (6 critic-only): two shared CPU cores"),
    "reduced-research": Preset("reduced-research",
                               _sizes(train_step="research", ohio_cql="research"), seeds=(0,),
                               description="the reduced schedule, pretrained on the research "
                                           "code's data (3-minute steps)"),
    "paper": Preset("paper", _sizes(width=256, cql_updates=200_000, checkpoint_every=10_000,
                                    online_episodes=3_000, critic_episodes=200,
                                    eval_every=50, train_step="research",
                                    ohio_cql="research"),
                    seeds=(0, 1, 2),
                    description="the paper's schedule (3,000 online episodes, 200 "
                                "critic-only; width 256, 200k CQL updates); for a GPU"),
}


class TransferDomain(Domain):
    """NYC OHIO CQL -> Shenzhen SAC fine-tuning as a grid of cells (module docstring)."""

    name = "vehicle_routing_transfer"
    rows = tuple(POLICIES)
    columns = COLUMNS
    presets = PRESETS
    normalisation = (f"Normalised score 100 × profit on {TARGET} / the 6-step "
                     "receding-horizon oracle's mean profit on the same evaluation episodes; "
                     f"agents pretrained offline (OHIO CQL) on {SOURCE}.")
    spread = "seeds"
    #: The OHIO CQL pretrained (:data:`.scenario.OHIO_CQLS`, the research code's first).
    choices = {"ohio_cql": OHIO_CQLS}

    def grid(self, preset: Preset, seeds: Sequence[int]) -> list[Cell]:
        out = []
        for row in self.rows:
            out.append(self.cell(row, "behaviour", "behaviour", row, 0, preset))
            for column in COLUMNS[1:]:
                out += [self.cell(row, column, "OHIO", "CQL-SAC", s, preset) for s in seeds]
        return out

    def transfer_cells(self, preset: str, rows: Sequence[str] | None = None,
                       seeds: int | Sequence[int] | None = None, **overrides: int
                       ) -> list[Cell]:
        """The grid's cells of ``rows`` and ``seeds`` with ``overrides`` of the preset's
        sizes as options (the agent cells only; the behaviour cells have none)."""
        unknown = sorted(set(overrides) - set(_OVERRIDABLE))
        if unknown:
            raise InputError(f"{self.name} cannot override {unknown}; choose from "
                             f"{list(_OVERRIDABLE)}.")
        given = {k: v for k, v in overrides.items() if v is not None}
        return [c if c.column == "behaviour" or not given
                else dataclasses.replace(c, options=Options({**dict(c.options), **given}))
                for c in self.cells(preset, rows=rows, seeds=seeds)]

    # ------------------------------------------------------------------ one cell
    def run_cell(self, cell: Cell, context: CellContext) -> CellOutcome:
        if cell.dataset not in self.rows or cell.column not in COLUMNS:
            raise InputError(f"{self.name} has no cell ({cell.dataset!r}, {cell.column!r}); "
                             f"rows {list(self.rows)}, columns {list(COLUMNS)}.")
        b = _budget(cell, context)
        policy, episodes = cell.dataset, b["eval_episodes"]
        reference = float(np.mean(self._profits(context, "oracle", episodes)))
        behaviour = self._profits(context, policy, episodes)
        if cell.column == "behaviour":
            return CellOutcome(scores=behaviour, reference=reference, learner=False,
                               budget={"policy": policy, "eval_episodes": episodes})
        scores, metrics, used = self._agent(cell, context, b, reference, behaviour)
        curve = metrics.pop("validation_curve")
        return CellOutcome(scores=scores, reference=reference, metrics=metrics,
                           validation_curve=curve, learner=True, budget={**b, **used})

    # ------------------------------------------------------------------ artefacts
    def _profits(self, context: CellContext, policy: str, episodes: int) -> list[float]:
        """``policy``'s (or the oracle's) profits on the Shenzhen evaluation episodes."""
        key = ("profits", TARGET, policy, episodes, EVAL_SEED, CITIES[TARGET].step_minutes)
        return context.shared(key, lambda: [float(s.profit) for s in evaluate_policy(
            TARGET, policy, episodes, EVAL_SEED)])

    def _relabelled(self, context: CellContext, city: str, policy: str, episodes: int
                    ) -> Any:
        minutes = train_step_minutes(city, context.budget)
        key = ("relabelled", city, policy, episodes, DATA_SEED, minutes)
        return context.shared(key, lambda: relabel_dataset(
            collect(city, policy, episodes, DATA_SEED, step_minutes=minutes), progress=False))

    def _pretrained(self, cell: Cell, context: CellContext, b: dict[str, int]) -> Any:
        """The seed's OHIO CQL agent trained on the NYC dataset (built once, resumable)."""
        from ohio_opt.rl import CQL, Graph

        from .agents import AgentSettings, agent_returns, make_learner, ohio_dataset

        n_val, every = b["validation_episodes"], validation_interval(b["cql_updates"])
        choice = self.choice(context.budget, "ohio_cql")
        key = ("cql", SOURCE, cell.dataset, cell.seed, b["width"], b["cql_updates"],
               b["dataset_episodes"], train_step_minutes(SOURCE, context.budget), "validation",
               n_val, every, VALIDATION_SEED, *(() if choice == "ours" else (choice,)))
        folder = context.progress_dir(key)
        sc = load_scenario(SOURCE)

        def build() -> dict[str, Any]:
            high = self._relabelled(context, SOURCE, cell.dataset, b["dataset_episodes"])
            settings = AgentSettings(steps=b["cql_updates"], hidden=b["width"],
                                     device=context.device, ohio_cql=choice)
            cql = make_learner("OHIO", "CQL", sc, cell.seed, settings)
            folder.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            # Checkpointed in the shared folder: whichever cell of the seed resumes it.
            cql.fit(ohio_dataset(high, sc.n_regions, cql), b["cql_updates"],
                    checkpoint_path=folder / "progress.pt",
                    checkpoint_interval=max(1, min(b["checkpoint_every"], b["cql_updates"])),
                    progress=False, validate_every=every,
                    validate=lambda a: float(np.mean(agent_returns("OHIO", a, sc, n_val,
                                                                   VALIDATION_SEED))))
            cql.save(folder / "last.pt")
            return {"last": str(folder / "last.pt"), "seconds": time.perf_counter() - t0}

        run = context.shared(key, build)
        cql = CQL.from_checkpoint(run["last"], graph=Graph(sc.adjacency))
        return cql, float(run["seconds"])

    def _agent(self, cell: Cell, context: CellContext, b: dict[str, int], reference: float,
               behaviour: list[float]) -> tuple[list[float], dict[str, Any], dict[str, Any]]:
        from ohio_opt.rl import FineTuneSchedule

        from .agents import (
            AgentSettings,
            agent_returns,
            make_env,
            make_sac,
            make_vector_env,
            ohio_dataset,
        )

        cql, pretrain_seconds = self._pretrained(cell, context, b)
        sc = load_scenario(TARGET)
        online, critic = b["online_episodes"], b["critic_episodes"]
        schedule = FineTuneSchedule(critic_only_episodes=critic, offline_ratio_start=0.5,
                                    offline_ratio_end=0.0, offline_decay_episodes=online)
        settings = AgentSettings(hidden=b["width"], device=context.device)
        # The pretrained CQL's head (the research OHIO CQL's Dirichlet, or our tanh-Gaussian).
        sac = make_sac(sc, cell.seed, schedule, settings, head=cql.config.head)
        sac.initialize_from(cql)  # weights and feature statistics; Shenzhen's graph stays
        episodes = b["eval_episodes"]
        before = agent_returns("OHIO", sac, TARGET, episodes, EVAL_SEED)
        used = {"family": "OHIO", "batch_size": settings.batch_size,
                "ohio_cql": self.choice(context.budget, "ohio_cql")}
        if cell.column == "zero-shot":
            return [float(v) for v in before], {"pretrain_seconds": pretrain_seconds,
                                                "validation_curve": cql.validation_curve}, {
                **used, "validation_every": validation_interval(b["cql_updates"])}
        # The Shenzhen dataset; the copied per-feature statistics (the identity for the
        # research OHIO CQL's raw inputs) standardise it as the NYC policy saw its data.
        data = ohio_dataset(self._relabelled(context, TARGET, cell.dataset,
                                             b["dataset_episodes"]), sc.n_regions, cql)
        checks: dict[int, float] = {0: float(before.mean())}
        every = b["eval_every"]

        def check(episode: int, _: float) -> None:
            if (episode + 1) % every == 0 and episode + 1 < online:
                checks[episode + 1] = float(agent_returns("OHIO", sac, TARGET, episodes,
                                                          EVAL_SEED).mean())

        env = (make_env("OHIO", sc, sac) if b["num_envs"] == 1
               else make_vector_env("OHIO", sc, sac, b["num_envs"]))
        t0 = time.perf_counter()
        n_val, val_every = b["validation_episodes"], validation_interval(online)
        train = np.asarray(sac.train_online(
            env, online, offline_dataset=data, seed=DATA_SEED + 1 + cell.seed * SEED_STRIDE,
            progress=False, callback=check, validate_every=val_every,
            validate=lambda a: float(np.mean(agent_returns("OHIO", a, TARGET, n_val,
                                                           VALIDATION_SEED)))), dtype=float)
        seconds = time.perf_counter() - t0
        after = agent_returns("OHIO", sac, TARGET, episodes, EVAL_SEED)
        checks[online] = float(after.mean())
        norm = 100.0 / reference
        done = sorted(checks)
        metrics = {
            "eval_episodes_done": done,
            "eval_scores": [norm * checks[k] for k in done],
            "training_scores": [float(v) for v in norm * train],
            "zero_shot": norm * float(before.mean()),
            "behaviour": norm * float(np.mean(behaviour)),
            "critic_only_episodes": critic,
            "pretrain_seconds": pretrain_seconds,
            "train_seconds": seconds,
            "validation_curve": sac.validation_curve,
        }
        return [float(v) for v in after], metrics, {
            **used, "env_steps": online * sc.settings.episode_steps,
            "validation_every_episodes": val_every}

    # ------------------------------------------------------------------ claims
    def claims(self, table: Any) -> list[ClaimCheck]:
        """The paper's claims about its fine-tuning figure, checked on ``table``
        (three-valued, :mod:`ohio_opt.experiments.claims`; the behaviour column is a fixed
        policy). The paper shows the curves only, so neither is checked on its numbers.

        1. Fine-tuning improves on the zero-shot copy: per row, the fine-tuned score at
           least the zero-shot one.
        2. The policy stays above the row's Shenzhen behaviour policy throughout
           fine-tuning: every point of the stored learning curve (the fine-tuned cell's
           ``eval_scores``, from the zero-shot copy to the end) above it.
        """
        def improves(f: Figures) -> Verdict | None:
            return all_of(at_least(f.get(r, "fine-tuned", f"{r} fine-tuned"),
                                   f.get(r, "zero-shot")) for r in self.rows)

        def throughout(f: Figures) -> Verdict | None:
            parts: list[Verdict | None] = []
            for r in self.rows:
                curve = f.curve(r, "fine-tuned", "eval_scores", label=f"{r} curve")
                behaviour = f.get(r, "behaviour")
                if curve is None or behaviour is None:
                    parts.append(None)  # a row not run: the claim cannot hold
                    continue
                low = min(curve, key=lambda g: g.mean)
                part = all_of(above(point, behaviour) for point in curve)
                if part is not None:
                    parts.append(Verdict(part.outcome, part.lean, part.reasons,
                                         f"{r}: lowest of {len(curve)} points {low.mean:.1f} "
                                         f"vs behaviour {behaviour.mean:.1f}"))
            return all_of(parts)

        rules = [("fine-tuning improves on the zero-shot transfer", improves),
                 ("the policy stays above the behaviour policy throughout fine-tuning "
                  "(every point of the fine-tuning curve)", throughout)]
        return [check(name, rule, table, self.paper_table, fixed=("behaviour",))
                for name, rule in rules]


def _budget(cell: Cell, context: CellContext) -> dict[str, int]:
    """The preset's sizes with the cell's options over them, checked."""
    b: dict[str, int] = {}
    for name in _OVERRIDABLE:
        value = cell.options.get(name, context.budget[name])
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{cell}: {name} must be an integer; got {value!r}.")
        b[name] = value
    for name in _OVERRIDABLE:
        if b[name] < (0 if name == "critic_episodes" else 1):
            raise InputError(f"{cell}: {name} must be "
                             f"{'non-negative' if name == 'critic_episodes' else 'positive'}; "
                             f"got {b[name]}.")
    if b["online_episodes"] % b["num_envs"]:
        raise InputError(f"{cell}: online_episodes ({b['online_episodes']}) must be a "
                         f"multiple of num_envs ({b['num_envs']}).")
    return b


DOMAIN = TransferDomain()
