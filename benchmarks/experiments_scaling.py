"""The experiment layer on Ray: a quick grid on 1 and 2 workers, relabelling 10^6 windows.

1. Reacher's quick grid (``--rows``, default HR: 8 cells, each collecting or loading the
   shared dataset, relabelling, training BC and evaluating) run in-process
   (``backend="local"``) and as Ray tasks on a local Ray with 1 and with 2 CPUs; every run
   starts from an empty store and an empty cache (after one untimed warm-up cell).
   Printed: wall times and the speed-up of 2 workers over 1 (and over in-process).
2. Relabelling 10^6 windows of the linear domain's finite-horizon LQR (horizon 3, batched
   Gauss-Newton) serially on one thread, serially on two threads, and sharded by episode
   over 2 Ray workers of one thread each; the outputs are checked to be byte-identical.
   Printed: wall times and the ratios.
3. Evaluating a hierarchical agent (a high-level map, the point mass's explicit low-level
   policy through CasADi) for 400 episodes of 200 steps, serially and sharded over 2 Ray
   workers (``evaluate(..., backend="ray")``); the returns and lengths are checked to be
   the serial ones, bit for bit. Printed: wall times and the ratios, with the workers
   started in the timed run and with them warm (a second run on the same Ray).

    python benchmarks/experiments_scaling.py            # the full run
    python benchmarks/experiments_scaling.py --quick    # 2 cells, 10^5 windows, 100 episodes
"""

from __future__ import annotations

import argparse
import functools
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import ray  # noqa: E402

import ohio_opt as oo  # noqa: E402
from ohio_opt.experiments import Store, run_cells  # noqa: E402
from ohio_opt.problems.linear import SETTINGS, collect, controller  # noqa: E402
from ohio_opt.problems.reacher.experiment import ReacherDomain  # noqa: E402


def grid(rows: list[str], columns: list[str] | None) -> None:
    domain = ReacherDomain()
    cells = domain.cells("quick", rows=rows, columns=columns)
    # One untimed cell first: imports and compiled maps are then warm for the in-process run
    # (the Ray workers are fresh processes and pay them in their timings).
    with tempfile.TemporaryDirectory() as tmp:
        run_cells(cells[:1], store=Store(Path(tmp) / "r"), cache=Path(tmp) / "c",
                  progress=False, domains={"reacher": domain})
    times = {}
    for label, backend, cpus in (("in-process", "local", None), ("Ray, 1 worker", "ray", 1),
                                 ("Ray, 2 workers", "ray", 2)):
        with tempfile.TemporaryDirectory() as tmp:
            if cpus is not None:
                ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False,
                         configure_logging=False)
            t = time.perf_counter()
            report = run_cells(cells, backend=backend, store=Store(Path(tmp) / "results"),
                               cache=Path(tmp) / "cache", progress=False,
                               domains={"reacher": domain})
            times[label] = time.perf_counter() - t
            if cpus is not None:
                ray.shutdown()
            if not report.ok:
                raise SystemExit(report.summary())
        print(f"  {label:<16} {len(cells)} cells  {times[label]:7.1f} s", flush=True)
    one, two = times["Ray, 1 worker"], times["Ray, 2 workers"]
    print(f"  speed-up 2 workers / 1 worker: {one / two:.2f}x; 2 workers / in-process: "
          f"{times['in-process'] / two:.2f}x")


def relabel(windows: int) -> None:
    steps = 150  # 50 windows of 3 steps per episode
    episodes = windows // (steps // 3)
    traj = collect(SETTINGS[6], episodes=episodes, steps=steps, horizon=3, finite_horizon=True)
    pols, dyn = controller(SETTINGS[6], horizon=3)
    inv = oo.derive_inverse(pols, dyn, horizon=3, method="gauss_newton")
    n = len(traj) // 3
    print(f"  {n:,} windows ({episodes:,} episodes of {steps} steps), Gauss-Newton, T = 3",
          flush=True)
    runs = {}
    out = {}
    for label, kw in (("serial, 1 thread", {"threads": 1}),
                      ("serial, 2 threads", {"threads": 2}),
                      ("Ray, 2 workers x 1 thread", {"backend": "ray"})):
        if kw.get("backend") == "ray":
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        t = time.perf_counter()
        out[label] = oo.relabel(traj, inv, progress=False, **kw)
        runs[label] = time.perf_counter() - t
        if kw.get("backend") == "ray":
            ray.shutdown()
        print(f"  {label:<26} {runs[label]:7.1f} s  ({n / runs[label]:,.0f} windows/s)",
              flush=True)
    ref = out["serial, 1 thread"]
    for label, ds in out.items():
        same = all(np.asarray(ref[f]).tobytes() == np.asarray(ds[f]).tobytes()
                   for f in ref.fields)
        if not same:
            raise SystemExit(f"{label}: the relabelled dataset differs from the serial one")
    print("  every output byte-identical to the serial one")
    s1, s2, r2 = (runs[k] for k in ("serial, 1 thread", "serial, 2 threads",
                                     "Ray, 2 workers x 1 thread"))
    print(f"  Ray 2 workers vs serial 1 thread: {s1 / r2:.2f}x; vs serial 2 threads: "
          f"{s2 / r2:.2f}x")


def evaluation(episodes: int) -> None:
    import casadi as ca

    from ohio_opt.agent import HierarchicalAgent
    from ohio_opt.declarations import ExplicitPolicy
    from ohio_opt.rl import pointmass as pm

    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 2)
    v = (u - s) / pm.STEP
    low = ExplicitPolicy(state=s, goal=u, action=v / ca.fmax(1.0, ca.norm_2(v)))
    agent = HierarchicalAgent(lambda obs: 0.5 * np.asarray(obs), low, horizon=5,
                              state_fn=lambda obs: obs[:2])
    make = functools.partial(pm.PointMassEnv, horizon=200)
    print(f"  {episodes} episodes of 200 steps, hierarchical agent (explicit low level)",
          flush=True)
    runs, out = {}, {}
    # The first Ray run starts its workers (imports included); the second reuses them.
    for label, backend in (("serial", "local"), ("Ray, 2 workers", "ray"),
                           ("Ray, 2 workers, warm", "ray")):
        if label == "Ray, 2 workers":
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        t = time.perf_counter()
        out[label] = oo.evaluate(agent, make, episodes, seed=0, backend=backend)
        runs[label] = time.perf_counter() - t
        print(f"  {label:<26} {runs[label]:7.1f} s  ({episodes * 200 / runs[label]:,.0f} "
              "steps/s)", flush=True)
    ray.shutdown()
    a = out["serial"]
    for b in (out["Ray, 2 workers"], out["Ray, 2 workers, warm"]):
        if (a.returns.tobytes() != b.returns.tobytes()
                or a.lengths.tolist() != b.lengths.tolist()):
            raise SystemExit("the episodes evaluated on Ray differ from the serial ones")
    print("  every episode identical to the serial run")
    print(f"  Ray 2 workers vs serial: {runs['serial'] / runs['Ray, 2 workers']:.2f}x "
          f"(workers started in the run), "
          f"{runs['serial'] / runs['Ray, 2 workers, warm']:.2f}x (workers warm)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 cells and 10^5 windows")
    parser.add_argument("--rows", nargs="+", default=["HR"])
    parser.add_argument("--windows", type=int, default=None)
    parser.add_argument("--skip-grid", action="store_true")
    parser.add_argument("--skip-relabel", action="store_true")
    parser.add_argument("--episodes", type=int, default=None)
    parser.add_argument("--skip-evaluate", action="store_true")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average "
          f"{', '.join(f'{v:.1f}' for v in os.getloadavg())}")
    if not args.skip_grid:
        columns = ["analytic", "End-to-End"] if args.quick else None
        print(f"1. Reacher quick grid, rows {args.rows}")
        grid(args.rows, columns)
    if not args.skip_relabel:
        print("2. relabelling")
        relabel(args.windows or (100_000 if args.quick else 1_000_000))
    if not args.skip_evaluate:
        print("3. evaluation")
        evaluation(args.episodes or (100 if args.quick else 400))


if __name__ == "__main__":
    main()
