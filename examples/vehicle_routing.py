"""Dynamic vehicle routing: behaviour policies against the oracle, datasets, relabelling.

For each city (NYC Brooklyn, Shenzhen downtown west) this prints

1. the profit of the oracle (receding-horizon time-expanded LP with the realised
   requests) planning 6 steps ahead, the paper's "MPC-Oracle (T = 6)" and the normaliser
   of its Table 4, and of the one planning to the episode end, and of the four behaviour
   policies INF, DTV, PROP, DISP, as mean +- std over the evaluation episodes, with the
   normalised score ``100 * profit / oracle`` by either oracle and the paper's behaviour
   score beside it. The settings are the paper's: 4-minute steps in NYC, 3 in Shenzhen
   (``--step-minutes`` overrides them); DTV's open requests are the requests expected
   over the next 15 minutes (``--dtv-steps K``: over the next K steps; ``--dtv-requests
   unserved``: the current step's unserved ones);
2. the eight datasets (city x policy) collected with ``oo.Trajectories`` and relabelled
   with ``oo.relabel`` through ``oo.derive_inverse`` of the rebalancing LP (``"dual_lp"``):
   transitions, windows whose observed flows are optimal for the recovered goal, the
   largest distance to the closed form ``q_hat = q + inflow - outflow``, relabel time.

Profits are not directly comparable with the paper's: its simulator overwrote passenger
flows arriving on one pair at one step and lost 3-10 % of the fleet per episode; ours
conserves it (see ``problems/vehicle_routing/env.py``). Measured with this simulator (30
episodes, normalised by the 6-step oracle), the behaviour scores are NYC INF 95.7, DTV
89.5, PROP 81.4, DISP 42.5 and Shenzhen 92.1 / 92.8 / 80.9 / 66.7 (paper 98.5 / 89.4 /
85.7 / 45.8 and 90.9 / 92.8 / 84.5 / 73.5). DTV's 15-minute window is the one that
matches the paper's two DTV scores (next step's forecast alone gives 84.9 / 86.5; see
``DTV``). The PROP and DISP gaps come mostly from fleet conservation: the research code,
which loses vehicles, differs from the paper there too.

With ``--inf-grid`` it prints INF's mean profit over the appendix's grid (NYC H = 2..7 x
rho = 1..7, Shenzhen H = 2..6 x rho = 1..6), each cell beside the paper's raw return; the
default INF settings are the paper's picks (NYC H = 6, rho = 3; Shenzhen H = 3, rho = 1).
Measured (2 episodes per cell), our INF is nearly flat over the grid (NYC 53-59k, Shenzhen
61-65k) where the paper's rises with H in NYC (27k at H = 2 to 57k at H = 6) and falls
for H >= 4 in Shenzhen (61k to 43-53k): our region-level surplus-to-deficit reading of
INF does not reproduce the paper's sensitivity to H, though it matches its best cells.

With ``--agents`` it also prints the paper's Table 4, run by ``ohio_opt.experiments.run_cells``
over the cells of ``ohio_opt.problems.vehicle_routing.experiment.DOMAIN`` at ``--preset``
(``quick``, ``reduced``, ``paper``; that module's docstring lists every size and what a
cell does). Cells already in the store (``--results``, default ``results``; for the quick
preset ``quick-results`` under the cache root, ``$OHIO_CACHE`` or ``~/.cache/ohio-opt``, so
that smoke runs leave the repository alone) are read back,
not rerun, so this is the same table as ``ohio run vehicle_routing --preset P`` followed by
``ohio results table vehicle_routing --preset P``:

3. eight dataset rows (city x behaviour policy; ``--cities`` / ``--rows`` select them),
   columns the behaviour policy, E2E SAC / BC / IQL / CQL (the research code's end-to-end
   baseline), E2E (shares) SAC / BC / IQL / CQL (ours, no paper figure) and OHIO SAC / BC /
   IQL / CQL
   (``--columns``), each cell the normalised score ``100 * profit / oracle`` (the 6-step
   oracle) as mean +- std over the seeds (``--seeds N``: seeds 0..N-1; default the
   preset's), the paper's value in parentheses (``ohio_opt.problems.paper.TABLE4``); then
   the budget line and each of the paper's claims checked on the numbers (OHIO >= E2E with
   the same algorithm, OHIO >= the behaviour policy, E2E SAC fails while OHIO SAC holds),
   and the online SAC agents' training profits (normalised, mean over seeds, from the
   stored records). ``--backend ray`` runs one Ray task per cell; ``--device cuda`` trains
   on a GPU (meant for ``--preset paper``: width 256, 200k updates, 3 seeds).

Two separate modes train agents outside the table (their numbers are not Table 4 cells):

- ``--diagnostics`` trains the first seed of every offline learner (E2E, E2E (shares)
  and OHIO x BC, IQL, CQL) on each dataset at the preset's width and updates through
  ``fit_with_diagnostics`` and prints, every ``--diagnostics-every`` updates (default a
  fifth), the mean log-probability of the dataset actions per entry, the mean distance
  between the deployed action and the dataset's, the Dirichlet concentrations (sum,
  median, share below one, share at the numerical floor) and the Gaussian scales
  (``agents.head_diagnostics``).
- ``--transfer`` runs the paper's fine-tuning figure instead of the rows above, as the
  cells of ``ohio_opt.problems.vehicle_routing.transfer.DOMAIN`` (``ohio run
  vehicle_routing_transfer``; that module's docstring gives every size) through
  ``run_cells`` at ``--preset``, into the ``--results`` store (cells already there are
  read back, not rerun): an OHIO CQL agent trained offline on the NYC dataset of
  ``--transfer-policy`` is copied into an OHIO SAC agent on Shenzhen
  (``SAC.initialize_from``), evaluated there zero-shot and fine-tuned online for
  ``--transfer-episodes`` episodes (by preset: quick 2, reduced 30, paper 3,000) with the
  Shenzhen dataset of the same policy as the offline share of each batch (0.5 falling to
  0; the critics learn alone for the first ``--transfer-critic-episodes`` episodes: quick
  1, reduced 6, paper 200, a fifth of ``--transfer-episodes`` when that is given), with
  the deterministic policy evaluated every ``--transfer-eval-every`` episodes and at the
  end. It prints, from the stored records (mean over ``--seeds``), the Shenzhen behaviour
  policy, the zero-shot and the fine-tuned scores, those evaluations and the normalised
  score of each (stochastic) training episode, and plots them (``--out``, default
  ``examples/output``). The flags override the preset's sizes of the agent cells, which
  are then stored apart from the preset's own; the evaluation episodes are the preset's
  (``--episodes`` does not apply), and ``--dataset-episodes`` sets both cities' datasets.
  (Before the runner domain, this mode trained in the example itself, evaluating on
  ``--episodes`` episodes; the numbers now come from the store.)

    python examples/vehicle_routing.py --quick          # CI: 2 episodes each
    python examples/vehicle_routing.py --episodes 3 --inf-grid   # the appendix's INF grid
    python examples/vehicle_routing.py [--episodes 10] [--dataset-episodes 500] [--out DIR]
    python examples/vehicle_routing.py --quick --agents --cities nyc_brooklyn
    python examples/vehicle_routing.py --agents --preset reduced    # the stored Table 4
    python examples/vehicle_routing.py --agents --columns behaviour "OHIO IQL" --seeds 3
    python examples/vehicle_routing.py --agents --preset paper --device cuda  # a GPU
    python examples/vehicle_routing.py --diagnostics --cities nyc_brooklyn
    python examples/vehicle_routing.py --transfer [--transfer-episodes 30]
    python examples/vehicle_routing.py --transfer --preset paper --device cuda
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt.evaluate import normalised_score
from ohio_opt.problems.paper import TABLE4, cell_text
from ohio_opt.problems.vehicle_routing import (
    CITIES,
    DTV,
    DTV_REQUESTS,
    INF,
    POLICIES,
    Oracle,
    RebalancingLP,
    closed_form_goals,
    collect,
    evaluate_policy,
    load_scenario,
    relabel_dataset,
)
from ohio_opt.problems.vehicle_routing.experiment import DOMAIN
from ohio_opt.problems.vehicle_routing.transfer import DOMAIN as TRANSFER
from ohio_opt.problems.vehicle_routing.transfer import SOURCE, TARGET

# Evaluation and collection draw from separate seed streams (the DOMAIN's).
EVAL_SEED = 100
DATA_SEED = 200
# The appendix's INF grid search: raw returns in thousands, rows H, columns rho = 1, 2, ...
PAPER_INF_GRID: dict[str, dict[int, tuple[float, ...]]] = {
    "nyc_brooklyn": {
        2: (27.25, 27.20, 27.18, 27.09, 26.95, 26.89, 26.89),
        3: (39.70, 38.30, 39.17, 39.30, 29.30, 39.30, 39.30),
        4: (49.50, 50.08, 50.54, 50.55, 50.55, 50.55, 50.55),
        5: (52.88, 54.21, 54.23, 54.23, 54.23, 54.23, 54.20),
        6: (56.22, 57.24, 57.25, 57.25, 57.25, 57.25, 57.25),
        7: (56.68, 56.04, 56.04, 56.22, 56.22, 56.22, 56.20),
    },
    "shenzhen_downtown_west": {
        2: (60.1, 60.2, 60.1, 60.1, 60.1, 60.0),
        3: (60.9, 59.6, 59.6, 59.8, 60.0, 60.1),
        4: (52.97, 50.65, 51.50, 51.79, 52.00, 60.10),
        5: (50.83, 44.62, 44.19, 44.19, 44.19, 52.10),
        6: (48.61, 43.13, 43.44, 43.44, 43.44, 44.19),
    },
}
FAMILIES = ("E2E", "E2E (shares)", "OHIO")


def agent_settings(preset: str, device: str, algo: str = "CQL") -> Any:
    """``AgentSettings`` at the runner preset's width, ``algo``'s updates and OHIO CQL."""
    from ohio_opt.problems.vehicle_routing.agents import AgentSettings

    sizes = DOMAIN.preset(preset).sizes
    return AgentSettings(steps=int(sizes[f"{algo.lower()}_updates"]),
                         hidden=int(sizes["width"]), device=device,
                         ohio_cql=str(sizes.get("ohio_cql", "research")))


def _row(name: str, profits: np.ndarray, oracle_mean: float, oracle_end_mean: float,
         paper: str = "–") -> str:
    return (f"| {name} | {profits.mean():,.0f} ± {profits.std():,.0f} | "
            f"{normalised_score(profits, oracle_mean):.1f} | "
            f"{normalised_score(profits, oracle_end_mean):.1f} | {paper} |")


def inf_grid(city: str, episodes: int, **settings: object) -> str:
    """INF's mean profit (thousands) over the appendix's grid, the paper's in parentheses."""
    paper = PAPER_INF_GRID.get(city)
    if paper is None:
        return f"(no INF grid in the paper for {city})"
    rhos = range(1, len(next(iter(paper.values()))) + 1)
    lines = ["| H | " + " | ".join(f"rho {r}" for r in rhos) + " |",
             "|---|" + "---:|" * len(rhos)]
    for h, row in paper.items():
        cells = [np.mean([s.profit for s in evaluate_policy(city, INF(h, float(r)), episodes,
                                                            EVAL_SEED, **settings)]) / 1e3
                 for r in rhos]
        lines.append(f"| {h} | " + " | ".join(
            f"{c:.2f} ({p:.2f})" for c, p in zip(cells, row, strict=True)) + " |")
    return "\n".join(lines)


def table4(preset: str, rows: list[str], columns: list[str] | None, seeds: int | None,
           results: Path, backend: str, device: str, progress: bool) -> tuple[str, bool]:
    """Table 4's cells of ``rows`` through ``run_cells`` (stored cells are read back), the
    table rendered from the store with the claims and the SAC training profits.

    Returns the text and whether every cell ran."""
    from ohio_opt.experiments import Store, build_table, render_markdown, run_cells

    cells = DOMAIN.cells(preset, rows=rows, columns=columns, seeds=seeds)
    report = run_cells(cells, store=results, backend=backend, device=device,
                       progress=progress, domains={DOMAIN.name: DOMAIN})
    for failure in report.failed:
        print(f"failed: {failure.cell}: {failure.error}", file=sys.stderr)
    store = Store(results)
    lines = [render_markdown(build_table(DOMAIN, store, preset))]
    wanted = {c.id for c in cells}
    curves: dict[str, list[np.ndarray]] = {}
    for r in store.records(DOMAIN.name, preset):
        # The online learners' (SAC's) records keep their training returns.
        if (r.cell.id in wanted and "training_returns" in r.outcome.metrics
                and r.cell.dataset.endswith(" INF")):
            city = r.cell.dataset.rsplit(" ", 1)[0]
            returns = np.asarray(r.outcome.metrics["training_returns"], dtype=float)
            curves.setdefault(f"{city} {r.cell.family} {r.cell.algorithm}", []).append(
                100 * returns / r.outcome.reference)
    if curves:
        lines += ["", "Online SAC training episodes (stochastic policy), normalised, mean "
                  "over seeds:", ""]
        lines += [f"- {name} ({len(runs)} seed(s)): " + ", ".join(
            f"{v:.0f}" for v in np.mean(runs, axis=0)) for name, runs in curves.items()]
    return "\n".join(lines), report.ok


def diagnostics(preset: str, device: str, city: str, highs: dict[str, oo.HighLevelDataset],
                trajs: dict[str, oo.Trajectories], every: int | None) -> str:
    """The first seed of every offline learner on ``city``'s datasets through
    ``fit_with_diagnostics`` at the preset's sizes: one line per diagnostics checkpoint."""
    from ohio_opt.problems.vehicle_routing.agents import (
        ALGOS_OF,
        family_dataset,
        fit_with_diagnostics,
        make_learner,
    )

    sc = load_scenario(city)
    diag: dict[str, list[dict[str, float]]] = {}
    for name in POLICIES:
        for kind in FAMILIES:
            for algo in ALGOS_OF[kind]:
                settings = agent_settings(preset, device, algo)
                learner = make_learner(kind, algo, sc, 0, settings)
                data = family_dataset(kind, trajs[name], highs[name], sc, learner)
                updates = settings.steps_for(algo)
                diag[f"{city} {name} {kind} {algo}"] = fit_with_diagnostics(
                    learner, data, updates, every or max(1, updates // 5),
                    goal_shares=kind == "OHIO")
    return _diagnostics_lines(diag)


def _diagnostics_lines(diag: dict[str, list[dict[str, float]]]) -> str:
    """One line per learner and diagnostics checkpoint (``head_diagnostics``)."""
    keys = ("log_prob_per_entry", "mode_abs_error", "concentration_sum",
            "concentration_median", "below_one", "at_floor", "std_mean")
    lines = []
    for label, rows in diag.items():
        for r in rows:
            lines.append(f"{label} @ {int(r['updates'])}: " + ", ".join(
                f"{k} {r[k]:.3g}" for k in keys if k in r))
    return "\n".join(lines)


def transfer(preset: str, policy: str, seeds: int | None, overrides: dict[str, int | None],
             results: Path, backend: str, device: str, out: Path, progress: bool
             ) -> tuple[str, bool]:
    """The transfer cells of ``policy`` through ``run_cells`` (stored cells are read back),
    summarised from the store, and the learning curve plotted to ``out``.

    Returns the text and whether every cell ran."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ohio_opt.experiments import Store, run_cells

    cells = TRANSFER.transfer_cells(preset, rows=[policy], seeds=seeds, **overrides)
    report = run_cells(cells, store=results, backend=backend, device=device,
                       progress=progress, domains={TRANSFER.name: TRANSFER})
    for failure in report.failed:
        print(f"failed: {failure.cell}: {failure.error}", file=sys.stderr)
    wanted = {c.id for c in cells}
    records = [r for r in Store(results).records(TRANSFER.name, preset) if r.cell.id in wanted]
    by_column: dict[str, list[Any]] = {}
    for r in records:
        by_column.setdefault(r.cell.column, []).append(r)
    if "fine-tuned" not in by_column:
        return "(no fine-tuned cell in the store)", report.ok

    def score(column: str) -> str:
        means = [float(np.mean(TRANSFER.normalise(np.asarray(r.outcome.scores),
                                                  r.outcome.reference)))
                 for r in by_column.get(column, [])]
        return f"{np.mean(means):.1f} ± {np.std(means):.1f}" if means else "–"

    tuned = by_column["fine-tuned"]
    m0, b = tuned[0].outcome.metrics, tuned[0].outcome.budget
    done = list(m0["eval_episodes_done"])
    evals = np.mean([r.outcome.metrics["eval_scores"] for r in tuned], axis=0)
    train = np.mean([r.outcome.metrics["training_scores"] for r in tuned], axis=0)
    behaviour = float(m0["behaviour"])
    lines = [
        f"## Transfer: OHIO CQL on {SOURCE} {policy} ({b['dataset_episodes']} episodes, "
        f"{b['cql_updates']} updates, width {b['width']}) -> SAC fine-tuning on {TARGET}, "
        f"{b['online_episodes']} episodes (actor frozen for {m0['critic_only_episodes']}; "
        f"offline share 0.5 -> 0); runner preset `{preset}`, {len(tuned)} seed(s), store "
        f"{results}", "",
        "| | normalised score (mean ± std over seeds) |", "|---|---:|",
        f"| {TARGET} {policy} (behaviour) | {score('behaviour')} |",
        f"| zero-shot (before fine-tuning) | {score('zero-shot')} |",
        f"| after fine-tuning | {score('fine-tuned')} |", "",
        f"deterministic policy after k episodes ({b['eval_episodes']} evaluation episodes "
        "each), normalised: " + ", ".join(f"{k}: {v:.1f}" for k, v in zip(done, evals,
                                                                         strict=True)),
        f"evaluations above the behaviour policy: {int((evals > behaviour).sum())} of "
        f"{evals.size}",
        "training episodes (stochastic policy), normalised: "
        + ", ".join(f"{v:.0f}" for v in train),
        f"training episodes above the behaviour policy: {int((train > behaviour).sum())} of "
        f"{train.size}"]
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(np.arange(1, train.size + 1), train, lw=0.8, alpha=0.6,
            label="training episodes (stochastic)")
    ax.plot(done, evals, "o-", label="deterministic policy")
    ax.axhline(behaviour, color="k", ls="--", label=f"{policy} behaviour")
    ax.axvline(float(m0["critic_only_episodes"]) + 0.5, color="grey", ls=":",
               label="actor starts")
    ax.set_xlabel(f"online episode on {TARGET}")
    ax.set_ylabel("normalised score")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path = out / "dvr_transfer.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    lines += ["", f"plot: {path}"]
    return "\n".join(lines), report.ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="2 episodes per row and the runner's quick preset (CI)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes of "
                        "the behaviour rows (Table 4 uses the preset's)")
    parser.add_argument("--dataset-episodes", type=int, default=None,
                        help="episodes per dataset of the relabelling rows and --diagnostics "
                             "(default: the preset's, 500 = the research code's 10,000 "
                             "transitions; --quick 2)")
    parser.add_argument("--out", type=Path, default=None,
                        help="save the datasets here (and --transfer's plot; default "
                             "examples/output for the plot)")
    parser.add_argument("--cities", nargs="*", default=list(CITIES))
    parser.add_argument("--inf-grid", action="store_true",
                        help="also print INF's profit over the appendix's (H, rho) grid, "
                             "beside the paper's")
    parser.add_argument("--step-minutes", type=int, default=None,
                        help="minutes per step in every city of the behaviour rows (default: "
                             "the paper's, NYC 4, Shenzhen 3)")
    parser.add_argument("--dtv-requests", default=DTV_REQUESTS[0], choices=DTV_REQUESTS,
                        help="DTV's open requests: the forecast over its window or this "
                             "step's unserved ones")
    parser.add_argument("--dtv-steps", type=int, default=None,
                        help="DTV's forecast window in steps (default: the steps in 15 "
                             "minutes, NYC 4, Shenzhen 5)")
    parser.add_argument("--agents", action="store_true",
                        help="Table 4 through the experiment runner at --preset, printed from "
                             "the store with the claims")
    parser.add_argument("--preset", choices=sorted(DOMAIN.presets), default=None,
                        help="the runner's budget: quick, reduced (default) or paper "
                             "(--quick: quick)")
    parser.add_argument("--rows", nargs="+", choices=DOMAIN.rows, default=None,
                        help="Table 4 rows (default: every row of --cities)")
    parser.add_argument("--columns", nargs="+", choices=DOMAIN.columns, default=None,
                        help="Table 4 columns (e.g. behaviour 'OHIO IQL'; default all)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="seeds 0..N-1 per agent cell (default: the preset's)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="run the cells here one after another, or one Ray task each")
    parser.add_argument("--device", default="cpu",
                        help="torch device of the agents (cpu, cuda)")
    parser.add_argument("--results", type=Path, default=None,
                        help="the results store of Table 4 and --transfer (default: "
                             "results; for the quick preset CACHE/quick-results)")
    parser.add_argument("--diagnostics", action="store_true",
                        help="separately from the table: log-probabilities of the dataset "
                             "actions, the Dirichlet concentrations and Gaussian scales of "
                             "every offline learner's first seed during training")
    parser.add_argument("--diagnostics-every", type=int, default=None,
                        help="updates between diagnostics (default: a fifth of the updates)")
    parser.add_argument("--transfer", action="store_true",
                        help="fine-tune an NYC-trained OHIO agent on Shenzhen with SAC (only)")
    parser.add_argument("--transfer-policy", default="INF", choices=POLICIES,
                        help="behaviour policy of the transfer's datasets")
    parser.add_argument("--transfer-episodes", type=int, default=None,
                        help="online SAC episodes on Shenzhen (default: the preset's, quick "
                             "2, reduced 30, paper 3,000)")
    parser.add_argument("--transfer-critic-episodes", type=int, default=None,
                        help="episodes in which only the critics learn (default: the "
                             "preset's, quick 1, reduced 6, paper 200; a fifth of "
                             "--transfer-episodes when that is given)")
    parser.add_argument("--transfer-eval-every", type=int, default=None,
                        help="evaluate the deterministic policy every this many episodes "
                             "(default: the preset's, quick 1, reduced 10, paper 50)")
    args = parser.parse_args(argv)
    preset = args.preset or ("quick" if args.quick else "reduced")
    if args.results is None:
        from ohio_opt.experiments import default_store

        args.results = default_store(preset)
    sizes = DOMAIN.preset(preset).sizes
    episodes = 2 if args.quick else args.episodes
    data_episodes = args.dataset_episodes or (2 if args.quick
                                              else int(sizes["dataset_episodes"]))
    for flag, value in (("--episodes", episodes), ("--dataset-episodes", data_episodes),
                        ("--step-minutes", args.step_minutes), ("--dtv-steps", args.dtv_steps),
                        ("--seeds", args.seeds), ("--diagnostics-every",
                                                  args.diagnostics_every)):
        if value is not None and value < 1:
            parser.error(f"{flag} must be positive")
    unknown = [c for c in args.cities if c not in CITIES]
    if unknown:
        parser.error(f"no scenario for {unknown}; choose from {sorted(CITIES)}")
    if args.agents or args.transfer or args.diagnostics:
        import torch

        torch.set_num_threads(1)
        try:
            agent_settings(preset, args.device)
        except oo.OhioError as err:
            parser.error(str(err))

    if args.transfer:
        online, critic = args.transfer_episodes, args.transfer_critic_episodes
        if critic is None and online is not None:
            critic = max(1, online // 5)
        for flag, value in (("--transfer-episodes", online),
                            ("--transfer-eval-every", args.transfer_eval_every)):
            if value is not None and value < 1:
                parser.error(f"{flag} must be positive")
        if critic is not None and critic < 0:
            parser.error("--transfer-critic-episodes must be non-negative")
        overrides = {"online_episodes": online, "critic_episodes": critic,
                     "eval_every": args.transfer_eval_every,
                     "dataset_episodes": args.dataset_episodes}
        t0 = time.perf_counter()
        try:
            text, ok = transfer(preset, args.transfer_policy, args.seeds, overrides,
                                args.results, args.backend, args.device,
                                args.out or Path(__file__).parent / "output",
                                progress=not args.quick)
        except oo.OhioError as err:
            parser.error(str(err))
        print("\n" + text + f" ({time.perf_counter() - t0:.0f} s)")
        return 0 if ok else 1

    city_settings: dict[str, object] = (
        {} if args.step_minutes is None else {"step_minutes": args.step_minutes})
    if args.diagnostics and city_settings:
        parser.error("--diagnostics trains on the paper's step lengths; drop --step-minutes")
    diag_lines: list[str] = []
    for city in args.cities:
        sc = load_scenario(city, **city_settings)
        st = sc.settings
        print(f"\n## {city}: {sc.n_regions} stations, fleet {int(sc.fleet.sum())}, "
              f"demand ratio {st.demand_ratio}, {st.step_minutes}-minute steps, "
              f"{st.episode_steps} steps, beta {st.beta}\n")
        t0 = time.perf_counter()
        oracle = np.array([s.profit for s in evaluate_policy(sc, "oracle", episodes,
                                                              EVAL_SEED)])
        oracle_time = time.perf_counter() - t0
        oracle_end = np.array([s.profit for s in evaluate_policy(sc, Oracle(horizon=None),
                                                                  episodes, EVAL_SEED)])
        print(f"Profit over {episodes} episodes; normalised score = 100 x profit / oracle, "
              "by the 6-step oracle (the paper's normaliser) and by the oracle planning to "
              "the episode end; the paper's behaviour score\n")
        print("| policy | profit | normalised (6-step oracle) | normalised (oracle to end) "
              "| paper |")
        print("|---|---|---|---|---|")
        print(_row("oracle, 6-step horizon", oracle, oracle.mean(), oracle_end.mean()))
        print(_row("oracle (to episode end)", oracle_end, oracle.mean(), oracle_end.mean()))
        served: dict[str, float] = {}
        for name in POLICIES:
            pol = DTV(args.dtv_requests, steps=args.dtv_steps) if name == "DTV" else name
            stats = evaluate_policy(sc, pol, episodes, EVAL_SEED)
            profits = np.array([s.profit for s in stats])
            served[name] = float(np.mean([s.served / s.requests for s in stats]))
            print(_row(name, profits, oracle.mean(), oracle_end.mean(),
                       cell_text(TABLE4, f"{city} {name}", "behaviour")))
        if args.inf_grid:
            print("\nINF grid: mean profit in thousands, rows H, columns rho (paper's raw "
                  "return in parentheses)\n")
            print(inf_grid(city, episodes, **city_settings))
        print(f"\n(oracle: {oracle_time / episodes:.2f} s per episode; share of requests "
              "served: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in served.items()) + ")")

        print(f"\nDatasets ({data_episodes} episodes each), relabelled with dual_lp\n")
        print("| dataset | transitions | profit | optimal windows | max abs(goal - closed "
              "form) | relabel s |")
        print("|---|---|---|---|---|---|")
        inverse = RebalancingLP(sc.n_regions).inverse()
        highs: dict[str, oo.HighLevelDataset] = {}
        trajs: dict[str, oo.Trajectories] = {}
        for name in POLICIES:
            traj = collect(sc, (DTV(args.dtv_requests, steps=args.dtv_steps)
                                if name == "DTV" else name),
                           data_episodes, DATA_SEED)
            t0 = time.perf_counter()
            high = relabel_dataset(traj, inverse)
            highs[name], trajs[name] = high, traj
            elapsed = time.perf_counter() - t0
            starts = high["start_index"]
            closed = closed_form_goals(high["idle"], traj.actions[starts], sc.n_regions)
            gap = float(np.max(np.abs(high["goals"] - closed)))
            print(f"| {city} {name} | {len(traj)} | {traj.metadata['profit_mean']:,.0f} | "
                  f"{100 * float(np.mean(high['converged'])):.1f}% | {gap:.1e} | "
                  f"{elapsed:.2f} |")
            if args.out is not None:
                args.out.mkdir(parents=True, exist_ok=True)
                traj.save(args.out / f"dvr_{city}_{name}.npz")
                high.save(args.out / f"dvr_{city}_{name}_relabelled.npz")
        if args.diagnostics:
            diag_lines.append(diagnostics(preset, args.device, city, highs, trajs,
                                          args.diagnostics_every))

    if diag_lines:
        print(f"\n## Head diagnostics (preset {preset}'s width and updates, first seed, not "
              "Table 4 cells; dataset actions' mean log-probability per entry, mean "
              "|deployed - dataset| share, Dirichlet concentrations, Gaussian scales)\n")
        print("\n".join(diag_lines))
    if args.agents:
        rows = args.rows or [r for r in DOMAIN.rows if r.rsplit(" ", 1)[0] in args.cities]
        if not rows:
            parser.error("no Table 4 rows for --cities; choose from "
                         f"{sorted({r.rsplit(' ', 1)[0] for r in DOMAIN.rows})}")
        t0 = time.perf_counter()
        try:
            text, ok = table4(preset, rows, args.columns, args.seeds, args.results,
                              args.backend, args.device, progress=not args.quick)
        except oo.OhioError as err:
            parser.error(str(err))
        print(f"\n## Table 4 (runner preset `{preset}`, store {args.results})\n")
        print(text)
        print(f"\n(Table 4: {time.perf_counter() - t0:.1f} s)")
        if not ok:
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
