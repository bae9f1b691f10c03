"""Supply chain, the paper's Table 5: behaviour policies, HEU/MPC datasets relabelled by the
LP's inverse, and (with ``--agents``) end-to-end and OHIO agents trained offline with
BC / IQL / CQL and online with SAC.

Runs the default environment, the research code's (see ``ohio_opt.problems.supply_chain``).
Prints, as markdown: the behaviour-policy rows (order-up-to heuristic with the paper's Heur
levels, the grid-searched order-up-to heuristic, MPC, MPC-Oracle: mean return ± std,
normalised score 100 x return / MPC-Oracle, constraint violations) for 1W3S, 1W10S and
1W10S-CAP; the behaviour scores beside the paper's Beh. column, each checked within 3
points; the datasets (HEU from the paper-level heuristic; size, relabel time, agreement
of the ``dual_lp`` goals with the appendix's closed form); and, with ``--agents``, Table 5:
rows 1W3S-Heur, 1W3S-MPC, 1W10S-Heur, 1W10S-MPC and the transfer row (trained on 1W10S-MPC,
tested on 1W10S-CAP); columns the behaviour policy, E2E SAC/BC/IQL/CQL and OHIO SAC/BC/IQL/CQL;
mean ± std over seeds of the normalised score with the paper's number beside each
(``ohio_opt.problems.paper.TABLE5``; "–" where the paper has none), a second table of
constraint violations per column, training seconds per column and the paper's claims
checked on the numbers. Writes the tables and a plot of returns per method (and SAC's
online training returns) under ``--out``.

Agents (``ohio_opt.problems.supply_chain.agents`` for the E2E and SAC plumbing): one MPNN
layer (messages both ways on each warehouse-store edge) and a two-layer MLP of width
``--hidden`` for every actor and critic; batch 100, reward scale 0.1, discount 0.99, the
IQL settings of the paper (expectile 0.9, temperature 3, actor 1e-4, critics 3e-4), CQL
alpha 1 without Lagrange. OHIO: goals through the LP (BC: tanh output, MSE; IQL: Gaussian;
CQL and SAC: tanh-Gaussian; all on goals scaled to [-1, 1]). E2E: environment actions
(production, shipment per store) per node, Beta heads scaled by each node's bound
(production capacity, store capacity) for BC (MSE on the mean) and IQL; CQL and SAC are
tanh-Gaussian on the same bounds scaled to [-1, 1]. SAC (temperature 0.3, fixed) learns
from scratch online on each configuration (one agent per configuration and seed serves
its Heur and MPC rows; the 1W10S agent is also the transfer row's), its observation
normaliser fitted on random rollouts. The transfer row deploys the 1W10S agents on
1W10S-CAP: OHIO through the CAP LP (goals clipped to the new capacities), E2E unchanged;
its behaviour column is the MPC of 1W10S-CAP. Features constant in training (the store
capacity) are scaled by their magnitude by ``ohio_opt.rl``'s observation normaliser, so
the new capacities reach the policies as values of order one.

Budget: the paper's width 256 and 20k+ updates do not fit 2 CPU cores; the defaults (width
32, 3000 BC / 2000 IQL / 800 CQL updates with 5 sampled actions per proposal, SAC 40
episodes = 1200 environment steps after 300 random ones, 3 seeds, 100 HEU and 50 MPC
episodes per dataset, 20 evaluation episodes) run the full table in about 40 minutes of
one core. ``--quick`` is a CI smoke run (well under a minute).

    python examples/supply_chain.py [--quick] [--agents] [--seeds 3] [--out DIR]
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
        c = sc.get_config(name)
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
        ctrl = sc.LPController(name)
        for label, key, episodes in (("HEU", "heuristic", args.episodes),
                                     ("MPC", "mpc", args.mpc_episodes)):
            t0 = time.perf_counter()
            traj = sc.collect(name, policies[name][key], episodes=episodes, seed=DATA_SEED)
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


ROWS: tuple[tuple[str, str, str, str], ...] = (
    # (row label, training dataset, test configuration, behaviour policy)
    ("1W3S-Heur", "1W3S-HEU", "1W3S", "heuristic"),
    ("1W3S-MPC", "1W3S-MPC", "1W3S", "mpc"),
    ("1W10S-Heur", "1W10S-HEU", "1W10S", "heuristic"),
    ("1W10S-MPC", "1W10S-MPC", "1W10S", "mpc"),
    ("1W10S-MPC -> CAP", "1W10S-MPC", "1W10S-CAP", "mpc"),
)
ALGOS = ("SAC", "BC", "IQL", "CQL")


def columns(algos: list[str]) -> list[str]:
    return ["behaviour", *(f"E2E {a}" for a in algos), *(f"OHIO {a}" for a in algos)]


def train_offline(family: str, algo: str, name: str, seed: int, args: argparse.Namespace,
                  data: dict[str, Any]) -> tuple[Any, Any]:
    """Train one offline agent; returns it and its deployment policy's factory."""
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl import BC, CQL, IQL, BCConfig, CQLConfig, IQLConfig
    from ohio_opt.rl.networks import NetworkConfig

    traj, hl = data[name]
    config = traj.metadata["config"]
    net = NetworkConfig(encoder="mpnn", hidden_dims=(args.hidden, args.hidden),
                        graph_hidden_dim=args.hidden)
    td = dict(network=net, seed=seed, batch_size=100, reward_scale=0.1, discount=0.99)
    high = sca.action_high(config)
    e2e = family == "E2E"
    capacity = high if e2e else None
    steps = args.steps
    if algo == "BC":
        steps = args.bc_steps
        cls: Any = BC
        # E2E: Beta x capacity, MSE on its mean; OHIO: tanh output on the scaled goals.
        cfg: Any = BCConfig(network=net, seed=seed, batch_size=100, loss="mse",
                            head="beta" if e2e else "deterministic")
    elif algo == "IQL":
        cls, cfg = IQL, IQLConfig(**td, head="beta" if e2e else "gaussian")
    else:
        cls, cfg = CQL, CQLConfig(**td, num_sampled_actions=args.cql_samples)
        steps = args.cql_steps
    agent = cls(cfg, traj.observations.shape[1:], (traj.actions.shape[1],),
                graph=sca.rl_graph(config), capacity=capacity)
    # E2E targets in the agent's action support (Beta: raw units; CQL's tanh: [-1, 1]).
    train = sca.e2e_dataset(traj, agent) if e2e else hl
    agent.fit(train, steps, progress=False)

    def policy(test: str) -> Any:
        if e2e:
            return sca.e2e_agent(agent, config)  # the training bounds
        return sca.ohio_agent(agent, test, hl.goal_low, hl.goal_high)

    return agent, policy


def train_online(family: str, config: str, seed: int, args: argparse.Namespace
                 ) -> tuple[Any, Any, list[float]]:
    """SAC from scratch online on ``config`` (E2E: environment actions; OHIO: LP goals)."""
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.rl.networks import NetworkConfig

    net = NetworkConfig(encoder="mpnn", hidden_dims=(args.hidden, args.hidden),
                        graph_hidden_dim=args.hidden)
    agent, returns = sca.train_sac(config, family == "OHIO", args.sac_episodes, seed, net,
                                   warmup_steps=args.sac_warmup)
    high = sca.action_high(config)

    def policy(test: str) -> Any:
        if family == "E2E":
            return sca.e2e_agent(agent, config)  # the training bounds
        return sca.ohio_agent(agent, test, np.zeros_like(high), high)

    return agent, policy, returns


def table5(args: argparse.Namespace, data: dict[str, Any], policies: dict[str, Any]
           ) -> tuple[list[str], dict[str, Any]]:
    """Train every agent (each training set and seed once), deploy on each row's test
    configuration over common demand paths, and render Table 5 and its violations."""
    try:
        import torch
    except ImportError as err:  # the offline-RL module is optional for this script
        return [f"(agents skipped: torch is not importable: {err})"], {}
    torch.set_num_threads(args.threads)
    unknown = set(args.algos) - set(ALGOS)
    if unknown:
        raise SystemExit(f"unknown --algos {sorted(unknown)}; choose from {list(ALGOS)}")
    algos = [a for a in ALGOS if a in args.algos]
    cols = columns(algos)
    rows = [ROWS[i - 1] for i in args.rows]
    trained: dict[tuple, Any] = {}
    seconds: dict[str, float] = {c: 0.0 for c in cols}
    scores: dict[tuple[str, str], list[float]] = {}
    returns: dict[tuple[str, str], list[float]] = {}
    violations: dict[tuple[str, str], int] = {}
    curves: dict[str, list[list[float]]] = {}
    for label, name, test, behaviour in rows:
        c = sc.get_config(test)
        demand = sc.sample_demands(c, args.eval, EVAL_SEED)
        ref = policies[test]["oracle_returns"]
        beh = policies[test]["results"][behaviour]  # same demand paths
        scores[label, "behaviour"] = [normalised_score(beh.returns, ref)]
        returns[label, "behaviour"] = [beh.mean]
        violations[label, "behaviour"] = int(beh.violations.sum())
        train_config = data[name][0].metadata["config"]
        for column in cols[1:]:
            family, algo = column.split()
            scores[label, column], returns[label, column] = [], []
            violations[label, column] = 0
            for seed in range(args.seeds):
                # SAC learns online from scratch: one agent per configuration, not dataset.
                key = ((family, algo, train_config, seed) if algo == "SAC"
                       else (family, algo, name, seed))
                if key not in trained:
                    t0 = time.perf_counter()
                    if algo == "SAC":
                        _, policy, curve = train_online(family, train_config, seed, args)
                        curves.setdefault(f"{family} SAC {train_config}", []).append(curve)
                    else:
                        _, policy = train_offline(family, algo, name, seed, args, data)
                    dt = time.perf_counter() - t0
                    seconds[column] += dt
                    trained[key] = policy
                    print(f"trained {column} on {name if algo != 'SAC' else train_config} "
                          f"(seed {seed}) in {dt:.0f} s", file=sys.stderr, flush=True)
                res = sc.evaluate(c, trained[key](test), demand=demand)
                scores[label, column].append(normalised_score(res.returns, ref))
                returns[label, column].append(res.mean)
                violations[label, column] += int(res.violations.sum())

    def cell(label: str, column: str) -> str:
        paper = cell_text(TABLE5, label, column)
        v = scores[label, column]
        if column == "behaviour":
            return f"{v[0]:.1f} ({paper})"
        return f"{np.mean(v):.1f} ± {np.std(v):.1f} ({paper})"

    head = "| row | " + " | ".join(cols) + " |"
    rule = "|---|" + "---:|" * len(cols)
    lines = [head, rule]
    lines += [f"| {label} | " + " | ".join(cell(label, col) for col in cols) + " |"
              for label, *_ in rows]
    lines += ["", "Constraint violations (nodes over capacity or orders beyond the warehouse "
              f"stock, summed over steps, {args.eval} episodes and {args.seeds} seed(s); "
              "behaviour: one run):", "", head, rule]
    lines += [f"| {label} | " + " | ".join(str(violations[label, col]) for col in cols) + " |"
              for label, *_ in rows]
    lines += ["", "Training seconds per column (all rows and seeds): " + ", ".join(
        f"{col} {seconds[col]:.0f}" for col in cols[1:])]
    lines += ["", *claims(scores, violations, algos)]
    result = {"scores": scores, "returns": returns, "violations": violations,
              "curves": curves, "columns": cols, "rows": rows,
              "oracle": {t: float(np.mean(policies[t]["oracle_returns"]))
                         for _, _, t, _ in rows}}
    return lines, result


def claims(scores: dict[tuple[str, str], list[float]], violations: dict[tuple[str, str], int],
           algos: list[str]) -> list[str]:
    """The paper's claims, checked on these numbers."""
    def m(label: str, column: str) -> float:
        return float(np.mean(scores[label, column]))

    out = ["Claims of the paper, checked on these numbers:", ""]
    have = {label for label, _ in scores}
    need = {"1W3S-Heur", "1W3S-MPC", "1W10S-Heur", "1W10S-MPC", "1W10S-MPC -> CAP"}
    if not need <= have:
        return [*out, f"- not checked: rows {sorted(need - have)} were not run (--rows)"]
    pairs = [(label, a) for label in ("1W3S-Heur", "1W3S-MPC") for a in algos]
    wins = [(label, a, m(label, f"OHIO {a}"), m(label, f"E2E {a}")) for label, a in pairs]
    ok = sum(o >= e for *_, o, e in wins)
    out.append(f"- OHIO >= E2E on 1W3S: {ok}/{len(wins)} pairs ("
               + "; ".join(f"{lab} {a}: {o:.1f} vs {e:.1f}" for lab, a, o, e in wins) + ")")
    if "CQL" in algos:
        cells = "; ".join(f"{lab}: E2E {m(lab, 'E2E CQL'):.1f}, OHIO {m(lab, 'OHIO CQL'):.1f}"
                          for lab in ("1W10S-Heur", "1W10S-MPC"))
        out.append(f"- E2E CQL collapses on 1W10S while OHIO CQL does not: {cells}")
    if "IQL" in algos:
        cap = "1W10S-MPC -> CAP"
        drop_o = m("1W10S-MPC", "OHIO IQL") - m(cap, "OHIO IQL")
        drop_e = m("1W10S-MPC", "E2E IQL") - m(cap, "E2E IQL")
        verdict = "supported" if drop_o <= 10 and drop_e > drop_o else "not supported"
        out.append(f"- transfer: OHIO IQL loses {drop_o:.1f} points (claim: <= 10), E2E IQL "
                   f"loses {drop_e:.1f}: {verdict}")
    ohio = sum(v for (_, col), v in violations.items() if col.startswith("OHIO"))
    e2e = sum(v for (_, col), v in violations.items() if col.startswith("E2E"))
    out.append(f"- OHIO constraint violations: {ohio} (E2E: {e2e})")
    return out


def plot(result: dict[str, Any], path: Path) -> str:
    """Mean return per method and row (error bars: std over seeds), and SAC's online
    training returns. Returns a note of what was written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "(plot skipped: matplotlib is not installed)"
    cols, rows = result["columns"], result["rows"]
    fig, axes = plt.subplots(1, 2, figsize=(15, 5), gridspec_kw={"width_ratios": [3, 1]})
    width = 0.8 / len(cols)
    for k, col in enumerate(cols):
        means = [np.mean(result["returns"][label, col]) for label, *_ in rows]
        stds = [np.std(result["returns"][label, col]) for label, *_ in rows]
        axes[0].bar(np.arange(len(rows)) + (k - len(cols) / 2 + 0.5) * width, means, width,
                    yerr=stds, label=col)
    for i, (_, _, test, _) in enumerate(rows):
        axes[0].hlines(result["oracle"][test], i - 0.4, i + 0.4, colors="k",
                       linestyles="dashed", label="MPC-Oracle" if i == 0 else None)
    axes[0].set_xticks(np.arange(len(rows)), [label for label, *_ in rows])
    axes[0].set_ylabel("mean episode return")
    axes[0].legend(fontsize=7, ncol=2)
    for name, runs in result["curves"].items():
        axes[1].plot(np.mean(runs, axis=0), label=name)
    axes[1].set_xlabel("online episode")
    axes[1].set_ylabel("training return (mean over seeds)")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return f"plot written to {path}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes for CI")
    parser.add_argument("--agents", action="store_true",
                        help="train and deploy the E2E and OHIO agents (Table 5)")
    parser.add_argument("--episodes", type=int, default=100, help="HEU dataset episodes")
    parser.add_argument("--mpc-episodes", type=int, default=50, help="MPC dataset episodes")
    parser.add_argument("--eval", type=int, default=20, help="evaluation episodes")
    parser.add_argument("--grid-episodes", type=int, default=20)
    parser.add_argument("--bc-steps", type=int, default=3000, help="BC updates per agent")
    parser.add_argument("--steps", type=int, default=2000, help="IQL updates per agent")
    parser.add_argument("--cql-steps", type=int, default=800, help="CQL updates per agent")
    parser.add_argument("--cql-samples", type=int, default=5,
                        help="CQL actions sampled per proposal")
    parser.add_argument("--sac-episodes", type=int, default=40,
                        help="online SAC episodes per agent (from scratch)")
    parser.add_argument("--sac-warmup", type=int, default=300,
                        help="SAC random-action steps before learning")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--rows", type=lambda x: [int(i) for i in x.split(",")],
                        default=[1, 2, 3, 4, 5],
                        help="Table 5 rows to run, 1-based: 1W3S-Heur=1, 1W3S-MPC=2, "
                             "1W10S-Heur=3, 1W10S-MPC=4, transfer=5")
    parser.add_argument("--hidden", type=int, default=32, help="MPNN and MLP width")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--algos", type=lambda x: x.split(","), default=list(ALGOS),
                        help="comma-separated subset of SAC,BC,IQL,CQL (both families)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "output",
                        help="write the tables and the plot here")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.mpc_episodes, args.eval, args.grid_episodes = 10, 2, 2, 5
        args.bc_steps, args.steps, args.cql_steps, args.cql_samples = 20, 20, 10, 2
        args.seeds, args.hidden = 1, 16
        args.sac_episodes, args.sac_warmup = 2, 30
    if not args.rows or any(not 1 <= i <= len(ROWS) for i in args.rows):
        raise SystemExit(f"--rows takes indices 1..{len(ROWS)}, got {args.rows}")
    logging.basicConfig(level=logging.WARNING)

    t0 = time.perf_counter()
    policies, lines = behaviour_rows(args)
    print(f"## Behaviour policies ({args.eval} evaluation episodes, common demand paths)\n")
    print("\n".join(lines))
    check = behaviour_check(policies)
    print("\n## Behaviour scores against the paper's Beh. column (within 3 points)\n")
    print("\n".join(check))
    data, dlines = dataset_rows(args, policies)
    print("\n## Datasets relabelled with derive_inverse (dual_lp)\n")
    print("\n".join(dlines))
    out_lines = ["## Behaviour policies", *lines, "", "## Behaviour against the paper",
                 *check, "", "## Datasets", *dlines]
    result: dict[str, Any] = {}
    if args.agents:
        alines, result = table5(args, data, policies)
        title = (f"## Table 5: normalised score 100 x return / MPC-Oracle, mean ± std over "
                 f"{args.seeds} seed(s), {args.eval} evaluation episodes; ours (paper). "
                 f"Offline: {args.bc_steps} BC, {args.steps} IQL and {args.cql_steps} CQL "
                 f"({args.cql_samples} sampled actions per proposal) updates; SAC: "
                 f"{args.sac_episodes} online episodes; MPNN width {args.hidden}.")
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
