"""Tables 2 and 3 of the paper on robosuite Lift and Door: IQL, OHIO, Observed State, HRL.

A front end over the experiment runner (``ohio_opt.problems.robosuite.experiment``'s
``DOMAIN``): each task's behaviour data (at ``quick`` and ``reduced`` the scripted expert
at several exploration-noise levels under the original OSC; at ``sac`` the paper's, the
replay buffer of the online SAC expert that ``python -m
ohio_opt.problems.robosuite.sac_experts --task TASK`` trains) is relabelled with the OSC's
inverse for every controller setting; IQL (the paper's settings; the research code's at
``sac``) is trained on the raw commands ("IQL"), on the
recovered goals ("OHIO", one policy per deployed controller) and on the observed next
pose ("Observed State"); every policy is deployed through robosuite's OSC under the
original, modified-stiffness and modified-damping gains with ``ohio_opt.evaluate``.
Table 3's HRL baselines learn the low level too: IQL on hindsight goals (the arm joints,
"HRL-joint", or the end-effector pose only, "HRL-reduced", one control step ahead) over an
MLP fitted to the logged torques, deployed on robosuite's JOINT_TORQUE controller under
the original gains; its "Door reduced data" row repeats Door OHIO and HRL-joint on 2 of
the 5 episodes per noise level. The
table prints ours beside the paper's, normalised as ``100 × return / the noise-free
scripted expert's return under the original OSC`` (at ``sac``, as the paper, the online
SAC agent's deterministic return), mean over seeds ± std over the seeds' means, with
the scripted expert's own columns and the paper's claims checked, then the same figures in
Table 3's layout.

It then prints the appendix's Door expert-data table
(``ohio_opt.problems.robosuite.expert_data``): BC on the logged commands (HIL) and on the
goals the OSC's inverse recovers for the deployed original controller (OHIO-IL), IQL on
those goals (OHIO-IQL) and a learned high level over a learned low level (HRL), on
noise-free expert episodes under the original OSC ("expert") and under all three
controller settings ("combined"); ``--tables robosuite`` leaves it out, ``--tables
robosuite_door_expert`` prints it alone (``--rows`` / ``--columns`` select Tables 2-3's
cells only).

    python examples/robosuite.py --quick                  # CI-sized: seconds per cell
    python examples/robosuite.py --preset reduced         # about 40 CPU-minutes
    python examples/robosuite.py --preset reduced --columns "Door IQL" "Door OHIO"

Finished cells are stored under ``--results`` (default ``results``; for the quick preset
``quick-results`` under the cache root, so that smoke runs leave the repository alone) and
are not run again; datasets, targets and policies are shared artefacts under the cache root
(``--cache``, default ``$OHIO_CACHE`` or ``~/.cache/ohio-opt``).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

# This file's name is the package's: without its folder on the path, `import robosuite`
# finds the installed robosuite rather than this script.
_HERE = str(Path(__file__).resolve().parent)
sys.path[:] = [p for p in sys.path if str(Path(p or ".").resolve()) != _HERE]

from ohio_opt.experiments import (  # noqa: E402
    Store,
    build_table,
    cache_root,
    render_markdown,
    run_cells,
)
from ohio_opt.problems.robosuite.experiment import DOMAIN, PRESETS, table3_markdown  # noqa: E402
from ohio_opt.problems.robosuite.expert_data import DOMAIN as EXPERT_DATA  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="reduced")
    parser.add_argument("--quick", action="store_true", help="--preset quick")
    parser.add_argument("--rows", nargs="+", choices=DOMAIN.rows, default=None)
    parser.add_argument("--columns", nargs="+", choices=DOMAIN.columns, default=None)
    parser.add_argument("--seeds", type=int, default=None, help="number of IQL seeds")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--results", type=Path, default=None,
                        help="the results store (default: results; for the quick preset "
                             "CACHE/quick-results)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="checkpoints and shared artefacts (default ~/.cache/ohio-opt)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "output")
    parser.add_argument("--verbose", action="store_true", help="log every cell as it finishes")
    parser.add_argument("--tables", nargs="+", choices=(DOMAIN.name, EXPERT_DATA.name),
                        default=[DOMAIN.name, EXPERT_DATA.name],
                        help="Tables 2-3 (robosuite) and / or the Door expert-data table")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s: %(message)s")
    preset = "quick" if args.quick else args.preset
    if args.results is None:
        root = args.cache if args.cache is not None else cache_root()
        args.results = root / "quick-results" if preset == "quick" else Path("results")
    store = Store(args.results)
    args.out.mkdir(parents=True, exist_ok=True)
    ok = True
    for dom in (DOMAIN, EXPERT_DATA):
        if dom.name not in args.tables:
            continue
        picked = {"rows": args.rows, "columns": args.columns} if dom is DOMAIN else {}
        cells = dom.cells(preset, seeds=args.seeds, **picked)
        report = run_cells(cells, backend=args.backend, store=store, cache=args.cache,
                           command=" ".join([Path(sys.executable).name, *sys.argv]),
                           domains={dom.name: dom})
        table = build_table(dom, store, preset)
        text = render_markdown(table)
        if dom is DOMAIN:
            text += "\n\nTable 3 (ours, the paper's in parentheses):\n\n" + table3_markdown(table)
        print(text)
        (args.out / f"{dom.name}_{preset}.md").write_text(text + "\n")
        print(report.summary())
        ok = ok and report.ok
    if not ok:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
