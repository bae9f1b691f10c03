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

With ``--agents`` it also trains agents offline on each relabelled dataset, and online with
SAC on each city, and prints the paper's Table 4 (``problems/vehicle_routing/agents.py``
describes the agents):

3. eight dataset rows (city x behaviour policy); columns the behaviour policy, E2E
   SAC / BC / IQL / CQL and OHIO SAC / BC / IQL / CQL. Each cell is the normalised score
   ``100 * profit / oracle`` as mean +- std over ``--seeds`` training seeds of each
   agent's mean profit over the evaluation episodes (the behaviour policy: over its
   episodes), with the paper's value in parentheses (``ohio_opt.problems.paper.TABLE4``;
   both normalise by the 6-step receding-horizon oracle). SAC is
   trained online from scratch (``train_sac``: ``--sac-episodes`` episodes, uniform random
   actions for the first ``--sac-warmup`` env steps, then one update per step) on each
   city, not on a dataset, so the four rows of a city share its SAC cells; its
   per-feature observation statistics are fitted on the observations of the city's four
   behaviour datasets pooled. OHIO SAC acts through ``make_env`` (goal
   shares ``2 s - 1`` -> the LP), E2E SAC through ``make_env`` (edge shares ``2 p - 1`` ->
   ``floor(share * idle)``, as deployed). OHIO: GCN + Dirichlet over stations
   (tanh-Gaussian on ``2 s - 1`` for CQL and SAC), deployed as an
   ``oo.HierarchicalAgent`` (horizon 1) over ``GoalController`` (shares -> integer
   counts -> rebalancing LP). E2E: the same GCN, a Gaussian per edge
   from the two endpoint embeddings (the share of the origin's idle vehicles), deployed
   directly with flows ``floor(share * idle)``, capped so no station sends more vehicles
   than it has. Settings (``AgentSettings``): IQL discount 0.97, temperature 3, expectile
   0.9, batch 100, reward scale 0.01, learning rates 1e-4 / 3e-4; CQL alpha 0.3, 10
   sampled actions, no Lagrange; BC mean squared error on the Dirichlet mean (OHIO) or
   the tanh mean (E2E), learning rate 1e-3; SAC discount 0.97, reward scale 0.01, fixed
   temperature 0.3 (``--sac-temperature``), learning rates 3e-4. The paper trains for
   200k updates; its datasets hold 10,000 transitions (500 twenty-step episodes), the
   default ``--dataset-episodes`` here (collection is cheap), while the
   update counts here are far smaller (``--steps``),
   so the numbers are a reduced-scale reproduction. Every agent is evaluated with
   ``oo.evaluate`` on the episodes of the behaviour policies.

After the table it prints each of the paper's claims with the measured figures: OHIO >=
E2E with the same algorithm (cells where it holds, and those where it fails); OHIO >= the
behaviour policy (per dataset, the best OHIO cell against the behaviour score); E2E SAC
fails while OHIO SAC holds (per city). With ``--diagnostics`` it trains the first seed of
every offline learner through ``fit_with_diagnostics`` and prints, every
``--diagnostics-every`` updates (default a fifth), the mean log-probability of the
dataset actions per entry, the mean distance between the deployed action and the
dataset's, the Dirichlet concentrations (sum, median, share below one, share at the
numerical floor) and the Gaussian scales (``agents.head_diagnostics``).

The same table runs cell by cell on the experiment runner, resumable, each finished cell
stored as JSON under ``results/vehicle_routing/<preset>/`` (``problems/vehicle_routing/
experiment.py``, presets ``quick``, ``reduced``, ``paper``)::

    ohio run vehicle_routing --preset reduced
    ohio results table vehicle_routing --preset reduced

or from here, ``--runner PRESET [--results DIR] [--seeds N] [--cities ...]
[--runner-columns ...]``: the cities' rows run through ``run_cells`` (cells already
stored are skipped) and Table 4 is printed from the store with the claims.

``--preset paper`` sets the paper's budget where the flags are left at their defaults:
width 256, 200k updates per offline agent, 3 seeds, 10 evaluation episodes, 500-episode
datasets, 3,000 online SAC episodes, and for ``--transfer`` 200 critic-only episodes with
the offline share decaying 0.5 -> 0 over 3,000 episodes. Meant for a GPU: add ``--device
cuda`` (an error names the problem when torch sees no GPU).

With ``--transfer`` it runs a small version of the paper's fine-tuning figure instead:

4. an OHIO CQL agent trained offline on the NYC dataset of ``--transfer-policy`` is
   copied into an OHIO SAC agent on Shenzhen (the GCN and per-node MLPs share weights
   over stations, and the observation statistics are per feature, so only the graph
   changes: ``SAC.initialize_from``), evaluated there zero-shot, fine-tuned online for
   ``--transfer-episodes`` episodes with ``SAC.train_online(..., offline_dataset=...)``
   (the Shenzhen dataset of the same policy; the critics learn alone for the first
   ``--transfer-critic-episodes`` episodes, by default a fifth of them, and the offline
   share of each batch falls from 0.5 to 0 over the run), with the deterministic policy
   evaluated every ``--transfer-eval-every`` episodes and at the end. It prints those
   evaluations and the normalised score of each (stochastic) training episode beside the
   Shenzhen behaviour policy's, and plots them (``--out``, default ``examples/output``).

    python examples/vehicle_routing.py --quick          # CI: 2 episodes each
    python examples/vehicle_routing.py --episodes 3 --inf-grid   # the appendix's INF grid
    python examples/vehicle_routing.py [--episodes 10] [--dataset-episodes 500] [--out DIR]
    python examples/vehicle_routing.py --quick --agents [--algos SAC,BC,IQL,CQL] [--kinds E2E,OHIO]
    python examples/vehicle_routing.py --agents --episodes 3 --dataset-episodes 10 \
        --steps 500 --hidden 64 --seeds 3      # a reduced-scale Table 4
    python examples/vehicle_routing.py --agents --algos SAC --sac-episodes 30  # SAC only
    python examples/vehicle_routing.py --transfer [--transfer-episodes 30]
    python examples/vehicle_routing.py --agents --diagnostics --cities nyc_brooklyn
    python examples/vehicle_routing.py --agents --preset paper --device cuda  # a GPU
    python examples/vehicle_routing.py --transfer --preset paper --device cuda
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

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
    node_features,
    relabel_dataset,
)
from ohio_opt.problems.vehicle_routing.agents import (
    KINDS,
    SAC_WARMUP_STEPS,
    AgentSettings,
    agent_returns,
    e2e_dataset,
    fit_with_diagnostics,
    make_env,
    make_learner,
    make_sac,
    ohio_dataset,
    train_sac,
)
from ohio_opt.rl import FineTuneSchedule

# Evaluation and collection draw from separate seed streams.
EVAL_SEED = 100
DATA_SEED = 200
# Episodes per offline dataset: the research code's 10,000 transitions of 20 steps.
DATASET_EPISODES = 500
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
# Table 4's columns: agent families and algorithms (SAC online, the others offline).
TABLE_KINDS = ("E2E", "OHIO")
TABLE_ALGOS = ("SAC", "BC", "IQL", "CQL")
# Training updates per agent (the paper: 200k) and seeds; --quick uses the QUICK_* values.
STEPS, QUICK_STEPS = 2000, 50
QUICK_IQL_STEPS, QUICK_CQL_STEPS = 20, 10
SEEDS, QUICK_SEEDS = 3, 2
# SAC from scratch: online episodes (20 steps each) and warm-up env steps per agent.
SAC_EPISODES, QUICK_SAC_EPISODES = 30, 2
QUICK_SAC_WARMUP = 20
# Paper's GNN: one GCN layer with a residual, MLP 256 per node (a narrower one in --quick).
HIDDEN, QUICK_HIDDEN = 256, 16
# Transfer: online SAC episodes on Shenzhen.
TRANSFER_EPISODES = 30
# --preset paper: the paper's budget (200k updates, width 256; SAC's schedule: 200
# critic-only episodes, then the offline share decays 0.5 -> 0 over 3,000 episodes).
PAPER_PRESET: dict[str, int] = {
    "hidden": 256, "steps": 200_000, "seeds": 3, "episodes": 10,
    "sac_episodes": 3_000, "transfer_episodes": 3_000, "transfer_critic_episodes": 200,
    "dataset_episodes": DATASET_EPISODES,
}


def apply_preset(args: argparse.Namespace) -> None:
    """Fill the settings left at their defaults from ``--preset`` (explicit flags win)."""
    if args.preset == "paper":
        defaults = {"episodes": 10, "dataset_episodes": DATASET_EPISODES}
        for key, value in PAPER_PRESET.items():
            if getattr(args, key) is None or getattr(args, key) == defaults.get(key):
                setattr(args, key, value)
    if args.transfer_episodes is None:
        args.transfer_episodes = TRANSFER_EPISODES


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


def _score_cell(values: np.ndarray, oracle_mean: float, paper: str) -> str:
    score = np.array([normalised_score(v, oracle_mean) for v in np.atleast_1d(values)])
    return f"{score.mean():.1f} ± {score.std():.1f} ({paper})"


def table4(rows: list[tuple[str, np.ndarray, float, dict[str, np.ndarray]]]) -> str:
    """Table 4 as markdown from ``(dataset, behaviour profits, oracle mean, agents)``.

    ``agents`` maps a column (``"OHIO BC"``) to the seeds' mean profits; columns without
    an entry print "not run".
    """
    columns = [f"{k} {a}" for k in TABLE_KINDS for a in TABLE_ALGOS]
    lines = ["| dataset | behaviour | " + " | ".join(columns) + " |",
             "|---|" + "---:|" * (len(columns) + 1)]
    for name, behaviour, oracle_mean, agents in rows:
        cells = [_score_cell(behaviour, oracle_mean, cell_text(TABLE4, name, "behaviour"))]
        for col in columns:
            paper = cell_text(TABLE4, name, col)
            cells.append(_score_cell(agents[col], oracle_mean, paper) if col in agents
                         else f"not run ({paper})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _mean_score(values: np.ndarray, oracle_mean: float) -> float:
    return float(np.mean([normalised_score(v, oracle_mean) for v in np.atleast_1d(values)]))


def claims(rows: list[tuple[str, np.ndarray, float, dict[str, np.ndarray]]]) -> str:
    """The paper's Table 4 claims, each with the measured figures (normalised scores)."""
    lines = []
    pairs, held = [], 0
    for name, _, oracle_mean, agents in rows:
        for algo in TABLE_ALGOS:
            if f"OHIO {algo}" in agents and f"E2E {algo}" in agents:
                o = _mean_score(agents[f"OHIO {algo}"], oracle_mean)
                e = _mean_score(agents[f"E2E {algo}"], oracle_mean)
                held += o >= e
                if o < e:
                    pairs.append(f"{name} {algo} {o:.1f} < {e:.1f}")
    total = sum(f"OHIO {a}" in ag and f"E2E {a}" in ag for *_, ag in rows for a in TABLE_ALGOS)
    if total:
        lines.append(f"- OHIO >= E2E with the same algorithm (paper: in every cell): holds in "
                     f"{held} of {total} cells" + (f"; fails: {'; '.join(pairs)}" if pairs
                                                    else ""))
    beh = []
    for name, behaviour, oracle_mean, agents in rows:
        b = _mean_score(behaviour, oracle_mean)
        ohio = {a: _mean_score(agents[f"OHIO {a}"], oracle_mean) for a in TABLE_ALGOS
                if f"OHIO {a}" in agents}
        if ohio:
            best = max(ohio, key=lambda a: ohio[a])
            beh.append((name, b, best, ohio[best], sum(v >= b for v in ohio.values()),
                        len(ohio)))
    if beh:
        lines.append(
            "- OHIO >= the behaviour policy (paper: NYC INF 98.1 vs 98.5, DISP 94.1 vs "
            "45.8): best OHIO >= behaviour in "
            f"{sum(r[3] >= r[1] for r in beh)} of {len(beh)} datasets; "
            + "; ".join(f"{n}: OHIO {a} {v:.1f} vs {b:.1f} ({k} of {m} OHIO cells >=)"
                        for n, b, a, v, k, m in beh))
    sac = {}
    for name, _, oracle_mean, agents in rows:
        city = name.rsplit(" ", 1)[0]
        if "E2E SAC" in agents and "OHIO SAC" in agents and city not in sac:
            sac[city] = (_mean_score(agents["E2E SAC"], oracle_mean),
                         _mean_score(agents["OHIO SAC"], oracle_mean))
    if sac:
        lines.append(
            "- E2E SAC fails while OHIO SAC holds (paper: -35.2 vs 98.0 NYC, -7.7 vs 95.5 "
            "Shenzhen): " + "; ".join(f"{c}: E2E {e:.1f}, OHIO {o:.1f}"
                                      for c, (e, o) in sac.items()))
    return "\n".join(lines) if lines else "(no cells to compare)"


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


def transfer(settings: AgentSettings, policy: str, online_episodes: int, data_episodes: int,
             eval_episodes: int, eval_every: int, critic_episodes: int | None,
             out: Path) -> None:
    """NYC-trained OHIO CQL -> Shenzhen SAC fine-tuning (see the module docstring, 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    source, target = "nyc_brooklyn", "shenzhen_downtown_west"
    t0 = time.perf_counter()
    sc_s, sc_t = load_scenario(source), load_scenario(target)
    oracle = float(np.mean([s.profit for s in evaluate_policy(target, "oracle", eval_episodes,
                                                               EVAL_SEED)]))
    behaviour = np.array([s.profit for s in evaluate_policy(target, policy, eval_episodes,
                                                             EVAL_SEED)])
    high_s = relabel_dataset(collect(source, policy, data_episodes, DATA_SEED))
    cql = make_learner("OHIO", "CQL", sc_s, 0, settings)
    cql.fit(ohio_dataset(high_s, sc_s.n_regions, cql), settings.steps_for("CQL"),
            progress=False)
    # The Shenzhen dataset; the copied per-feature statistics standardise it as the NYC
    # policy saw its training data.
    high_t = relabel_dataset(collect(target, policy, data_episodes, DATA_SEED))
    data_t = ohio_dataset(high_t, sc_t.n_regions, cql)
    critic_only = max(1, online_episodes // 5) if critic_episodes is None else critic_episodes
    schedule = FineTuneSchedule(critic_only_episodes=critic_only,
                                offline_ratio_start=0.5, offline_ratio_end=0.0,
                                offline_decay_episodes=online_episodes)
    sac = make_sac(sc_t, 0, schedule, settings)
    sac.initialize_from(cql)  # weights and feature statistics; Shenzhen's graph stays
    before = agent_returns("OHIO", sac, target, eval_episodes, EVAL_SEED)
    # The deterministic policy on the evaluation episodes, every eval_every episodes.
    checks: dict[int, float] = {0: float(before.mean())}

    def check(episode: int, _: float) -> None:
        if (episode + 1) % eval_every == 0 and episode + 1 < online_episodes:
            checks[episode + 1] = float(agent_returns("OHIO", sac, target, eval_episodes,
                                                      EVAL_SEED).mean())

    train = np.asarray(sac.train_online(make_env("OHIO", target, sac), online_episodes,
                                        offline_dataset=data_t, seed=DATA_SEED + 1,
                                        progress=False, callback=check))
    after = agent_returns("OHIO", sac, target, eval_episodes, EVAL_SEED)
    checks[online_episodes] = float(after.mean())
    score = 100 * train / oracle
    b = 100 * behaviour.mean() / oracle
    evals = {k: 100 * v / oracle for k, v in sorted(checks.items())}
    print(f"\n## Transfer: OHIO CQL on {source} {policy} ({data_episodes} episodes, "
          f"{settings.steps_for('CQL')} updates, width {settings.hidden}) -> SAC fine-tuning "
          f"on {target}, {online_episodes} episodes (actor frozen for "
          f"{schedule.critic_only_episodes}; offline share 0.5 -> 0)\n")
    print("| | normalised score |")
    print("|---|---:|")
    print(f"| {target} {policy} (behaviour) | {b:.1f} ± "
          f"{100 * behaviour.std() / oracle:.1f} |")
    print(f"| zero-shot (before fine-tuning) | {100 * before.mean() / oracle:.1f} ± "
          f"{100 * before.std() / oracle:.1f} |")
    print(f"| after fine-tuning | {100 * after.mean() / oracle:.1f} ± "
          f"{100 * after.std() / oracle:.1f} |")
    print(f"\ndeterministic policy after k episodes ({eval_episodes} evaluation episodes "
          "each), normalised: " + ", ".join(f"{k}: {v:.1f}" for k, v in evals.items()))
    above = sum(v > b for v in evals.values())
    print(f"evaluations above the behaviour policy: {above} of {len(evals)}")
    print("training episodes (stochastic policy), normalised: "
          + ", ".join(f"{v:.0f}" for v in score))
    print(f"training episodes above the behaviour policy: {int((score > b).sum())} of "
          f"{score.size}")
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(np.arange(1, score.size + 1), score, lw=0.8, alpha=0.6,
            label="training episodes (stochastic)")
    ax.plot(list(evals), list(evals.values()), "o-", label="deterministic policy")
    ax.axhline(b, color="k", ls="--", label=f"{policy} behaviour")
    ax.axvline(schedule.critic_only_episodes + 0.5, color="grey", ls=":", label="actor starts")
    ax.set_xlabel("online episode on Shenzhen")
    ax.set_ylabel("normalised score")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path = out / "dvr_transfer.png"
    fig.savefig(path, dpi=120)
    print(f"\nplot: {path} ({time.perf_counter() - t0:.0f} s)")


def run_table(preset: str, cities: list[str], seeds: int | None, results: Path,
              device: str, columns: list[str] | None = None) -> int:
    """Table 4's cells of ``cities`` through ``run_cells``, printed from the store."""
    from ohio_opt.experiments import Store, build_table, render_markdown, run_cells
    from ohio_opt.problems.vehicle_routing.experiment import DOMAIN

    unknown = [c for c in cities if c not in {r.rsplit(" ", 1)[0] for r in DOMAIN.rows}]
    if unknown:
        raise SystemExit(f"Table 4 has no rows for {unknown}; choose from "
                         f"{sorted({r.rsplit(' ', 1)[0] for r in DOMAIN.rows})}")
    rows = [r for r in DOMAIN.rows if r.rsplit(" ", 1)[0] in cities]
    try:
        cells = DOMAIN.cells(preset, rows=rows, columns=columns, seeds=seeds)
    except oo.OhioError as err:
        raise SystemExit(str(err)) from err
    report = run_cells(cells, store=results, device=device, progress=False,
                       domains={DOMAIN.name: DOMAIN})
    print(render_markdown(build_table(DOMAIN, Store(results), preset)))
    for failure in report.failed:
        print(f"failed: {failure.cell}: {failure.error}", file=sys.stderr)
    return 1 if report.failed else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 episodes per row (CI)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--dataset-episodes", type=int, default=DATASET_EPISODES,
                        help=f"episodes per dataset (default {DATASET_EPISODES}: the research "
                             "code's 10,000 transitions)")
    parser.add_argument("--out", type=Path, default=None, help="save the datasets here")
    parser.add_argument("--cities", nargs="*", default=list(CITIES))
    parser.add_argument("--inf-grid", action="store_true",
                        help="also print INF's profit over the appendix's (H, rho) grid, "
                             "beside the paper's")
    parser.add_argument("--step-minutes", type=int, default=None,
                        help="minutes per step in every city (default: the paper's, NYC 4, "
                             "Shenzhen 3)")
    parser.add_argument("--dtv-requests", default=DTV_REQUESTS[0], choices=DTV_REQUESTS,
                        help="DTV's open requests: the forecast over its window or this "
                             "step's unserved ones")
    parser.add_argument("--dtv-steps", type=int, default=None,
                        help="DTV's forecast window in steps (default: the steps in 15 "
                             "minutes, NYC 4, Shenzhen 5)")
    parser.add_argument("--agents", action="store_true",
                        help="train E2E and OHIO agents offline on every dataset (Table 4)")
    parser.add_argument("--algos", default=",".join(TABLE_ALGOS),
                        help="comma-separated algorithms for --agents (SAC online; BC, IQL, "
                             "CQL offline)")
    parser.add_argument("--kinds", default=",".join(KINDS),
                        help="comma-separated agent families for --agents (E2E, OHIO)")
    parser.add_argument("--hidden", type=int, default=None,
                        help=f"GCN / MLP width of the agents (default {HIDDEN}; --quick "
                             f"{QUICK_HIDDEN})")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"training updates per agent (default {STEPS}; --quick "
                             f"{QUICK_STEPS})")
    parser.add_argument("--iql-steps", type=int, default=None,
                        help="training updates of IQL agents (default: --steps; --quick "
                             f"{QUICK_IQL_STEPS})")
    parser.add_argument("--cql-steps", type=int, default=None,
                        help="training updates of CQL agents (default: --steps; --quick "
                             f"{QUICK_CQL_STEPS})")
    parser.add_argument("--sac-episodes", type=int, default=None,
                        help=f"online episodes of each SAC agent (default {SAC_EPISODES}; "
                             f"--quick {QUICK_SAC_EPISODES})")
    parser.add_argument("--sac-temperature", type=float, default=0.3,
                        help="SAC's fixed entropy temperature (default 0.3, the paper's)")
    parser.add_argument("--sac-warmup", type=int, default=None,
                        help="env steps of random actions before SAC learns (default "
                             f"{SAC_WARMUP_STEPS}; --quick {QUICK_SAC_WARMUP})")
    parser.add_argument("--seeds", type=int, default=None,
                        help=f"training seeds per agent (default {SEEDS}; --quick "
                             f"{QUICK_SEEDS})")
    parser.add_argument("--transfer", action="store_true",
                        help="fine-tune an NYC-trained OHIO agent on Shenzhen with SAC (only)")
    parser.add_argument("--transfer-policy", default="INF", choices=POLICIES,
                        help="behaviour policy of the transfer's datasets")
    parser.add_argument("--transfer-episodes", type=int, default=None,
                        help="online SAC episodes on Shenzhen (default 30; --preset paper "
                             f"{PAPER_PRESET['transfer_episodes']})")
    parser.add_argument("--transfer-critic-episodes", type=int, default=None,
                        help="episodes in which only the critics learn (default: a fifth "
                             "of --transfer-episodes)")
    parser.add_argument("--transfer-eval-every", type=int, default=10,
                        help="evaluate the deterministic policy every this many episodes")
    parser.add_argument("--preset", choices=("paper",), default=None,
                        help="the paper's budget: width 256, 200k updates per offline agent, "
                             "3 seeds, 10 evaluation episodes, SAC 3,000 episodes, transfer "
                             "200 critic-only episodes then the offline share 0.5 -> 0 over "
                             "3,000 (with --device cuda on a GPU); explicit flags win")
    parser.add_argument("--device", default="cpu",
                        help="torch device of the agents (cpu, cuda)")
    parser.add_argument("--diagnostics", action="store_true",
                        help="with --agents: log-probabilities of the dataset actions, the "
                             "Dirichlet concentrations and Gaussian scales of every offline "
                             "learner's first seed during training")
    parser.add_argument("--diagnostics-every", type=int, default=None,
                        help="updates between diagnostics (default: a fifth of the updates)")
    parser.add_argument("--runner", metavar="PRESET", default=None,
                        help="run Table 4 on the experiment runner at this preset (quick, "
                             "reduced, paper) and print it from the store")
    parser.add_argument("--results", type=Path, default=Path("results"),
                        help="the results store of --runner")
    parser.add_argument("--runner-columns", nargs="*", default=None,
                        help="only these columns of Table 4 with --runner (e.g. behaviour "
                             "'OHIO IQL')")
    args = parser.parse_args(argv)
    if args.runner is not None:
        return run_table(args.runner, args.cities, args.seeds, args.results, args.device,
                         args.runner_columns)
    apply_preset(args)
    episodes = 2 if args.quick else args.episodes
    data_episodes = 2 if args.quick else args.dataset_episodes
    algos = [a.strip().upper() for a in args.algos.split(",") if a.strip()]
    kinds = [k.strip().upper() for k in args.kinds.split(",") if k.strip()]
    unknown = [a for a in algos if a not in TABLE_ALGOS] + [k for k in kinds if k not in KINDS]
    if unknown:
        parser.error(f"unknown --algos / --kinds {unknown}; choose from "
                     f"{', '.join(TABLE_ALGOS)} and {', '.join(KINDS)}")
    offline_algos = [a for a in algos if a != "SAC"]
    sac_episodes = args.sac_episodes if args.sac_episodes is not None else (
        QUICK_SAC_EPISODES if args.quick else SAC_EPISODES)
    sac_warmup = args.sac_warmup if args.sac_warmup is not None else (
        QUICK_SAC_WARMUP if args.quick else SAC_WARMUP_STEPS)
    if sac_episodes < 1 or sac_warmup < 1 or args.sac_temperature <= 0:
        parser.error("--sac-episodes, --sac-warmup and --sac-temperature must be positive")
    steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else STEPS)
    n_seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if args.quick else SEEDS)
    hidden = args.hidden if args.hidden is not None else (
        QUICK_HIDDEN if args.quick else HIDDEN)
    if steps < 1 or n_seeds < 1 or hidden < 1:
        parser.error("--steps, --seeds and --hidden must be positive")
    iql_steps = args.iql_steps if args.iql_steps is not None or not args.quick else (
        QUICK_IQL_STEPS)
    cql_steps = args.cql_steps if args.cql_steps is not None or not args.quick else (
        QUICK_CQL_STEPS)
    for flag, value in (("--iql-steps", iql_steps), ("--cql-steps", cql_steps)):
        if value is not None and value < 1:
            parser.error(f"{flag} must be positive")
    try:
        settings = AgentSettings(steps=steps, hidden=hidden, iql_steps=iql_steps,
                                 cql_steps=cql_steps, sac_temperature=args.sac_temperature,
                                 device=args.device)
    except oo.OhioError as err:
        parser.error(str(err))
    if args.diagnostics_every is not None and args.diagnostics_every < 1:
        parser.error("--diagnostics-every must be positive")
    diagnostics: dict[str, list[dict[str, float]]] = {}
    if args.agents or args.transfer:
        import torch

        torch.set_num_threads(1)
    table_rows: list[tuple[str, np.ndarray, float, dict[str, np.ndarray]]] = []
    t_agents = t_sac = 0.0
    if args.step_minutes is not None and args.step_minutes < 1:
        parser.error("--step-minutes must be positive")
    if args.dtv_steps is not None and args.dtv_steps < 1:
        parser.error("--dtv-steps must be positive")
    city_settings: dict[str, object] = (
        {} if args.step_minutes is None else {"step_minutes": args.step_minutes})

    if args.transfer:
        if args.transfer_episodes < 1 or args.transfer_eval_every < 1:
            parser.error("--transfer-episodes and --transfer-eval-every must be positive")
        if args.transfer_critic_episodes is not None and args.transfer_critic_episodes < 0:
            parser.error("--transfer-critic-episodes must be non-negative")
        transfer(settings, args.transfer_policy, args.transfer_episodes, data_episodes,
                 episodes, args.transfer_eval_every, args.transfer_critic_episodes,
                 args.out or Path(__file__).parent / "output")
        return 0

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
        behaviour: dict[str, np.ndarray] = {}
        for name in POLICIES:
            pol = DTV(args.dtv_requests, steps=args.dtv_steps) if name == "DTV" else name
            stats = evaluate_policy(sc, pol, episodes, EVAL_SEED)
            profits = np.array([s.profit for s in stats])
            behaviour[name] = profits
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
            highs[name] = high
            trajs[name] = traj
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

        if args.agents:
            # SAC: trained online per city; the same cells in the city's four rows.
            sac_cells: dict[str, np.ndarray] = {}
            if "SAC" in algos:
                t0 = time.perf_counter()
                features = np.concatenate(
                    [node_features(trajs[p].observations, sc.n_regions) for p in POLICIES])
                for kind in kinds:
                    sac_cells[f"{kind} SAC"] = np.asarray([
                        agent_returns(kind, train_sac(kind, sc, features, sac_episodes, seed,
                                                      settings, sac_warmup)[0],
                                      sc, episodes, EVAL_SEED).mean()
                        for seed in range(n_seeds)])
                t_sac += time.perf_counter() - t0
                print(f"[SAC {city}: {time.perf_counter() - t0:.0f} s] " + ", ".join(
                    f"{k} {100 * v.mean() / oracle.mean():.1f}" for k, v in sac_cells.items()),
                      file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            for name in POLICIES:
                agents: dict[str, np.ndarray] = dict(sac_cells)
                for kind in kinds:
                    for algo in offline_algos:
                        means = []
                        for seed in range(n_seeds):
                            learner = make_learner(kind, algo, sc, seed, settings)
                            # Targets in the learner's action_support (2 s - 1 for tanh).
                            data = (ohio_dataset(highs[name], sc.n_regions, learner)
                                    if kind == "OHIO" else e2e_dataset(trajs[name], sc, learner))
                            updates = settings.steps_for(algo)
                            if args.diagnostics and seed == 0:
                                diagnostics[f"{city} {name} {kind} {algo}"] = (
                                    fit_with_diagnostics(
                                        learner, data, updates,
                                        args.diagnostics_every or max(1, updates // 5),
                                        goal_shares=kind == "OHIO"))
                            else:
                                learner.fit(data, updates, progress=False)
                            means.append(agent_returns(kind, learner, sc, episodes,
                                                       EVAL_SEED).mean())
                        agents[f"{kind} {algo}"] = np.asarray(means)
                table_rows.append((f"{city} {name}", behaviour[name], float(oracle.mean()),
                                   agents))
                # Progress on stderr: the row as it will appear in the table.
                print(f"[{t_agents + time.perf_counter() - t0:.0f} s] "
                      + table4(table_rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
            t_agents += time.perf_counter() - t0

    if args.agents:
        print(f"\n## Table 4: normalised score 100 x profit / oracle, mean ± std over "
              f"{n_seeds} seed(s) (behaviour: over episodes); paper in parentheses\n")
        updates = ", ".join(f"{a} {settings.steps_for(a)}" for a in offline_algos)
        sac_note = (f"SAC trained online per city, not per dataset (the same SAC cells in a "
                    f"city's four rows): {sac_episodes} episodes from scratch, {sac_warmup} "
                    "warm-up steps, features standardised on the city's four behaviour "
                    "datasets pooled" if "SAC" in algos else "SAC not run")
        print(f"({', '.join(kinds)} x {', '.join(algos)}; updates {updates or 'none'}; width "
              f"{hidden}, {data_episodes} dataset episodes, {episodes} evaluation episodes; "
              f"{sac_note})\n")
        print(table4(table_rows))
        print("\n## Claims of Table 4, measured\n")
        print(claims(table_rows))
        if diagnostics:
            print("\n## Head diagnostics (first seed; dataset actions' mean log-probability "
                  "per entry, mean |deployed - dataset| share, Dirichlet concentrations, "
                  "Gaussian scales)\n")
            print(_diagnostics_lines(diagnostics))
        print(f"\n(agents: offline {t_agents:.1f} s, SAC {t_sac:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
