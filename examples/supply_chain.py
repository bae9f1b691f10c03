"""Supply chain, the paper's Table 5: behaviour policies, HEU/MPC datasets relabelled by the
LP's inverse, and (with ``--agents``) end-to-end and OHIO agents trained offline with
BC / IQL / CQL and online with SAC, through the experiment runner.

Runs the research code's environment by default (``--variant paper_text`` for the paper's
text; see ``ohio_opt.problems.supply_chain``). Prints, as markdown: the behaviour-policy
rows (order-up-to heuristic with the paper's Heur levels, the grid-searched order-up-to
heuristic, MPC, MPC-Oracle: mean return ± std, normalised score 100 x return /
MPC-Oracle, constraint violations) for 1W3S, 1W10S and 1W10S-CAP; the behaviour scores
beside the paper's Beh. column, each checked within 3 points; the relabelling check (HEU
from the paper-level heuristic and MPC datasets of ``--episodes`` / ``--mpc-episodes``;
relabel time, agreement of the ``dual_lp`` goals with the appendix's closed form).

With ``--agents``, Table 5 is run by ``ohio_opt.experiments.run_cells`` over the cells of
``ohio_opt.problems.supply_chain.experiment.DOMAIN`` at ``--preset`` (``quick``,
``reduced``, ``wide``, ``paper``; the module docstring there lists every size: datasets of
the research code's 20,000 transitions, widths, updates, validation, SAC episodes). Cells
already in the store (``--results``) are read back, not rerun, so this is the same table as
``ohio run supply_chain --preset P`` and ``ohio results table supply_chain --preset P``.
Printed: rows 1W3S-Heur, 1W3S-MPC, 1W10S-Heur, 1W10S-MPC and the transfer row (trained on
1W10S-MPC, tested on 1W10S-CAP) by columns behaviour, E2E SAC/BC/IQL/CQL and OHIO
SAC/BC/IQL/CQL, mean ± std over seeds of the normalised score with the paper's number
beside each (``ohio_opt.problems.paper.TABLE5``); the constraint violations per column;
the last checkpoint beside the one selected on separate validation demand paths; the
training seconds; and the paper's claims checked on the numbers (OHIO >= E2E on 1W3S, E2E
CQL's collapse on 1W10S, the transfer row, zero violations for OHIO, OHIO SAC >= E2E
SAC). Writes the tables and a plot (returns per method; the SAC agents' online training
returns, both families from the same runs) under ``--out``.

    python examples/supply_chain.py [--quick] [--agents] [--preset reduced] \
        [--variant research_code|paper_text] [--seeds N] [--results DIR] [--out DIR]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt.evaluate import normalised_score
from ohio_opt.problems import supply_chain as sc
from ohio_opt.problems.paper import TABLE5, cell_text

CONFIGS = ("1W3S", "1W10S", "1W10S-CAP")
DATASET_CONFIGS = ("1W3S", "1W10S")
# Demand seeds: grid search, datasets and evaluation never share paths.
GRID_SEED, DATA_SEED, EVAL_SEED = 0, 100, 200


def fmt(mean: float, std: float) -> str:
    return f"{mean:.0f} ± {std:.0f}"


# The paper's Beh. column: (Table 5 row, configuration, behaviour policy).
BEHAVIOUR_CHECK: tuple[tuple[str, str, str], ...] = (
    ("1W3S-Heur", "1W3S", "heuristic"),
    ("1W3S-MPC", "1W3S", "mpc"),
    ("1W10S-Heur", "1W10S", "heuristic"),
    ("1W10S-MPC", "1W10S", "mpc"),
    ("1W10S-MPC -> CAP", "1W10S-CAP", "mpc"),
)
BEHAVIOUR_TOLERANCE = 3.0


def behaviour_rows(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    policies: dict[str, Any] = {}
    lines = [
        "| config | heuristic (paper levels) | heuristic (tuned) | MPC | MPC-Oracle | "
        "score heuristic | score tuned | score MPC | violations (H/T/M/O) | "
        "seconds (H/T/M/O) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in CONFIGS:
        c = sc.get_config(name, args.variant)
        demand = sc.sample_demands(c, args.eval, EVAL_SEED)
        heu = sc.behaviour_policy(c, "heuristic")
        tuned = sc.behaviour_policy(c, "heuristic_tuned", grid_episodes=args.grid_episodes,
                                    seed=GRID_SEED)
        mpc = sc.behaviour_policy(c, "mpc")
        policies[name] = {"heuristic": heu, "heuristic_tuned": tuned, "mpc": mpc}
        res = [sc.evaluate(c, p, demand=demand)
               for p in (heu, tuned, mpc, sc.behaviour_policy(c, "mpc_oracle"))]
        ref = res[3].returns
        policies[name]["oracle_returns"] = ref
        policies[name]["results"] = {"heuristic": res[0], "heuristic_tuned": res[1],
                                     "mpc": res[2]}
        lines.append(
            f"| {name} | " + " | ".join(fmt(r.mean, r.std) for r in res) + " | "
            + " | ".join(f"{normalised_score(r.returns, ref):.1f}" for r in res[:3]) + " | "
            f"{'/'.join(str(int(r.violations.sum())) for r in res)} | "
            f"{'/'.join(f'{r.seconds:.1f}' for r in res)} |"
        )
    return policies, lines


def behaviour_check(policies: dict[str, Any]) -> list[str]:
    """Our behaviour scores beside the paper's Beh. column, each checked within
    ``BEHAVIOUR_TOLERANCE`` points."""
    lines = ["| row | ours | paper | difference | within 3 |", "|---|---|---|---|---|"]
    for row, name, key in BEHAVIOUR_CHECK:
        ours = normalised_score(policies[name]["results"][key].returns,
                                policies[name]["oracle_returns"])
        paper = TABLE5[row, "behaviour"].mean
        ok = abs(ours - paper) <= BEHAVIOUR_TOLERANCE
        lines.append(f"| {row} | {ours:.1f} | {paper:.1f} | {ours - paper:+.1f} | "
                     f"{'yes' if ok else 'NO'} |")
    return lines


def dataset_rows(args: argparse.Namespace, policies: dict[str, Any]
                 ) -> tuple[dict[str, Any], list[str]]:
    data: dict[str, Any] = {}
    lines = [
        "| dataset | episodes | transitions | mean return | collect s | relabel s | "
        "converged | max abs(goal - closed form) | max duality gap |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in DATASET_CONFIGS:
        ctrl = sc.LPController(sc.get_config(name, args.variant))
        for label, key, episodes in (("HEU", "heuristic", args.episodes),
                                     ("MPC", "mpc", args.mpc_episodes)):
            t0 = time.perf_counter()
            traj = sc.collect(ctrl.config, policies[name][key], episodes=episodes,
                              seed=DATA_SEED)
            collect_s = time.perf_counter() - t0
            hl = sc.relabel_dataset(traj, ctrl)
            err = float(np.abs(hl.goals - ctrl.closed_form_goals(traj.actions)).max())
            data[f"{name}-{label}"] = (traj, hl)
            lines.append(
                f"| {name}-{label} | {episodes} | {len(hl)} | {traj.metadata['mean_return']:.0f} "
                f"| {collect_s:.1f} | {hl.metadata['relabel_seconds']:.2f} | "
                f"{hl.metadata['converged_rate']:.4f} | {err:.1e} | {hl.residual.max():.1e} |"
            )
    return data, lines


ALGOS = ("SAC", "BC", "IQL", "CQL")
ROW_LABELS = ("1W3S-Heur", "1W3S-MPC", "1W10S-Heur", "1W10S-MPC", "1W10S-MPC -> CAP")


def columns(algos: list[str]) -> list[str]:
    return ["behaviour", *(f"E2E {a}" for a in algos), *(f"OHIO {a}" for a in algos)]


def table5(args: argparse.Namespace) -> tuple[list[str], dict[str, Any]]:
    """Run Table 5's cells through the experiment runner (cells already in the store are
    read back, not rerun) and render them beside the paper's, with the violations, the
    validation-selected checkpoints beside the last ones and the paper's claims."""
    from ohio_opt.experiments import Store, build_table, run_cells
    from ohio_opt.experiments.table import claim_line
    from ohio_opt.problems.supply_chain.experiment import DOMAIN

    unknown = set(args.algos) - set(ALGOS)
    if unknown:
        raise SystemExit(f"unknown --algos {sorted(unknown)}; choose from {list(ALGOS)}")
    algos = [a for a in ALGOS if a in args.algos]
    cols = columns(algos)
    rows = [ROW_LABELS[i - 1] for i in args.rows]
    options = {} if args.variant == "research_code" else {"variant": args.variant}
    cells = [DOMAIN.cell(c.dataset, c.column, c.family, c.algorithm, c.seed, c.preset,
                         **options)
             for c in DOMAIN.cells(args.preset, rows=rows, columns=cols, seeds=args.seeds)]
    report = run_cells(cells, store=args.results, progress=not args.quick,
                       cache=args.cache, cpus_per_cell=args.threads, device=args.device)
    if not report.ok:
        for failure in report.failed:
            print(failure, file=sys.stderr)
        raise SystemExit(f"{len(report.failed)} cell(s) failed")
    wanted = {c.id for c in cells}
    store = Store(args.results)
    records = [r for r in store.records(DOMAIN.name, args.preset) if r.cell.id in wanted]
    table = build_table(DOMAIN, store, args.preset)
    by: dict[tuple[str, str], list[Any]] = {(r.cell.dataset, r.cell.column): []
                                            for r in records}
    for r in records:
        by[r.cell.dataset, r.cell.column].append(r)

    def cell(label: str, column: str) -> str:
        entry = table.get(label, column)
        paper = cell_text(TABLE5, label, column)
        if entry is None:
            return f"– ({paper})"
        if column == "behaviour":
            return f"{entry.mean:.1f} ({paper})"
        return f"{entry.text()} ({paper})"

    def total_violations(label: str, column: str) -> int:
        return int(sum(sum(r.outcome.violations or []) for r in by.get((label, column), [])))

    head = "| row | " + " | ".join(cols) + " |"
    rule = "|---|" + "---:|" * len(cols)
    lines = [head, rule]
    lines += [f"| {label} | " + " | ".join(cell(label, col) for col in cols) + " |"
              for label in rows]
    lines += ["", "Constraint violations (nodes over capacity or orders beyond the warehouse "
              "stock, summed over steps, evaluation episodes and seeds):", "", head, rule]
    lines += [f"| {label} | " + " | ".join(str(total_violations(label, col)) for col in cols)
              + " |" for label in rows]
    lines += ["", "Checkpoint selection (offline agents): the last checkpoint (the table) "
              "beside the one that scored best on separate validation demand paths, both "
              "evaluated on the same evaluation paths, mean over seeds (selected at update):",
              "", "| row | column | last | selected on validation |", "|---|---|---:|---:|"]
    for label in rows:
        for col in cols:
            recs = [r for r in by.get((label, col), []) if "selected" in r.outcome.metrics]
            if not recs:
                continue
            last = np.mean([r.outcome.metrics["normalised_last"] for r in recs])
            sel = np.mean([r.outcome.metrics["selected"]["normalised"] for r in recs])
            at = "/".join(str(r.outcome.metrics["selected"]["update"]) for r in recs)
            lines.append(f"| {label} | {col} | {last:.1f} | {sel:.1f} (at {at}) |")
    seconds = {col: sum(float(r.outcome.metrics.get("train_seconds", 0.0))
                        for r in records if r.cell.column == col) for col in cols[1:]}
    lines += ["", "Training seconds per column (shared agents counted per cell): " + ", ".join(
        f"{col} {seconds[col]:.0f}" for col in cols[1:]), "", table.budget_line()]
    lines += ["", "Claims of the paper, checked on these numbers:", ""]
    for check in DOMAIN.claims(table):
        lines.append(claim_line(check))
    ohio = sum(total_violations(label, col) for label in rows for col in cols
               if col.startswith("OHIO"))
    e2e = sum(total_violations(label, col) for label in rows for col in cols
              if col.startswith("E2E"))
    lines.append(f"- OHIO constraint violations: {ohio} (E2E: {e2e})")
    curves: dict[str, list[list[float]]] = {}
    for r in records:
        if "training_returns" in r.outcome.metrics and r.cell.dataset.endswith("MPC"):
            name = f"{r.cell.family} {r.cell.algorithm} {r.cell.dataset.split('-')[0]}"
            curves.setdefault(name, []).append(r.outcome.metrics["training_returns"])
    result = {"table": table, "records": by, "rows": rows, "columns": cols, "curves": curves}
    return lines, result


def plot(result: dict[str, Any], path: Path) -> str:
    """Mean return per method and row (error bars: std over seeds) beside MPC-Oracle, and
    the online SAC agents' training returns (the paper's training-curve figure, both
    families from the same runs). Returns a note of what was written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "(plot skipped: matplotlib is not installed)"
    cols, rows, by = result["columns"], result["rows"], result["records"]
    fig, axes = plt.subplots(1, 2, figsize=(15, 5), gridspec_kw={"width_ratios": [3, 1]})
    width = 0.8 / len(cols)
    for k, col in enumerate(cols):
        means, stds = [], []
        for label in rows:
            seed_means = [np.mean(r.outcome.scores) for r in by.get((label, col), [])]
            means.append(np.mean(seed_means) if seed_means else np.nan)
            stds.append(np.std(seed_means) if seed_means else 0.0)
        axes[0].bar(np.arange(len(rows)) + (k - len(cols) / 2 + 0.5) * width, means, width,
                    yerr=stds, label=col)
    for i, label in enumerate(rows):
        refs = [r.outcome.reference for recs in by.values() for r in recs
                if r.cell.dataset == label]
        if refs:
            axes[0].hlines(refs[0], i - 0.4, i + 0.4, colors="k", linestyles="dashed",
                           label="MPC-Oracle" if i == 0 else None)
    axes[0].set_xticks(np.arange(len(rows)), rows)
    axes[0].set_ylabel("mean episode return")
    axes[0].legend(fontsize=7, ncol=2)
    for name, runs in sorted(result["curves"].items()):
        axes[1].plot(np.mean(runs, axis=0), label=f"{name} ({len(runs)} seed(s))")
    axes[1].set_xlabel("online episode")
    axes[1].set_ylabel("training return (mean over seeds)")
    if result["curves"]:
        axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return f"plot written to {path}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="tiny sizes for CI (the runner's quick preset)")
    parser.add_argument("--agents", action="store_true",
                        help="train and deploy the E2E and OHIO agents (Table 5)")
    parser.add_argument("--variant", choices=sc.VARIANTS, default="research_code",
                        help="the environment: the research code's (default, which produced "
                             "the paper's table) or the paper text's")
    parser.add_argument("--preset", default="reduced",
                        help="the runner's budget for Table 5: quick, reduced, wide or paper")
    parser.add_argument("--episodes", type=int, default=100, help="HEU dataset episodes "
                        "of the relabelling check (the agents use the preset's datasets)")
    parser.add_argument("--mpc-episodes", type=int, default=50,
                        help="MPC dataset episodes of the relabelling check")
    parser.add_argument("--eval", type=int, default=20,
                        help="evaluation episodes of the behaviour rows")
    parser.add_argument("--grid-episodes", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=None,
                        help="seeds per Table 5 cell (default: the preset's)")
    parser.add_argument("--rows", type=lambda x: [int(i) for i in x.split(",")],
                        default=[1, 2, 3, 4, 5],
                        help="Table 5 rows to run, 1-based: 1W3S-Heur=1, 1W3S-MPC=2, "
                             "1W10S-Heur=3, 1W10S-MPC=4, transfer=5")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per cell")
    parser.add_argument("--device", default="cpu",
                        help="torch device of the learners (cuda for --preset paper)")
    parser.add_argument("--algos", type=lambda x: x.split(","), default=list(ALGOS),
                        help="comma-separated subset of SAC,BC,IQL,CQL (both families)")
    parser.add_argument("--results", type=Path, default=None,
                        help="the results store (default: results, or OUT/results with "
                             "--quick; a separate paper_text/ folder for that variant)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="checkpoints and shared datasets (default: $OHIO_CACHE or "
                             "~/.cache/ohio-opt)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "output",
                        help="write the tables and the plot here")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.mpc_episodes, args.eval, args.grid_episodes = 10, 2, 2, 5
        args.preset = "quick"
    if args.results is None:
        args.results = args.out / "results" if args.quick else Path("results")
    if args.variant != "research_code":
        args.results = args.results / args.variant
    if not args.rows or any(not 1 <= i <= len(ROW_LABELS) for i in args.rows):
        raise SystemExit(f"--rows takes indices 1..{len(ROW_LABELS)}, got {args.rows}")
    logging.basicConfig(level=logging.WARNING)

    t0 = time.perf_counter()
    policies, lines = behaviour_rows(args)
    print(f"## Behaviour policies ({args.eval} evaluation episodes, common demand paths; "
          f"environment: {args.variant})\n")
    print("\n".join(lines))
    check = behaviour_check(policies)
    print("\n## Behaviour scores against the paper's Beh. column (within 3 points)\n")
    print("\n".join(check))
    _, dlines = dataset_rows(args, policies)
    print("\n## Datasets relabelled with derive_inverse (dual_lp)\n")
    print("\n".join(dlines))
    out_lines = ["## Behaviour policies", *lines, "", "## Behaviour against the paper",
                 *check, "", "## Datasets", *dlines]
    result: dict[str, Any] = {}
    if args.agents:
        alines, result = table5(args)
        title = (f"## Table 5: normalised score 100 x return / MPC-Oracle, mean ± std over "
                 f"seeds; ours (paper). Runner preset `{args.preset}`, environment "
                 f"{args.variant}, store {args.results}.")
        print(f"\n{title}\n")
        print("\n".join(alines))
        out_lines += ["", title, "", *alines]
    else:
        print("\n(agents not trained: pass --agents for Table 5.)")
    wall = f"wall time: {time.perf_counter() - t0:.0f} s"
    print(f"\n{wall}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "supply_chain_tables.md").write_text("\n".join([*out_lines, "", wall]) + "\n")
    if result:
        print(plot(result, args.out / "supply_chain_returns.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
