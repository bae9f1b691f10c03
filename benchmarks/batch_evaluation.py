"""Batched CasADi evaluation: ``BatchedFunction`` (zero-copy ``Function.buffer``) against
CasADi's ``DM`` conversions of the same map, in one process, on the same inputs.

    python benchmarks/batch_evaluation.py [--quick]

The function is the shape of the OSC inverse's inner evaluation on robosuite windows: a
6-D goal, 350 per-window parameters (the goal-independent terms of 5 substeps), 35 torque
residuals and their 35 x 6 Jacobian. Prints, per batch size, the milliseconds per call of
each path, their ratio, and that the outputs agree bit for bit.
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import numpy as np

from ohio_opt._batch import BatchedFunction


def osc_like() -> ca.Function:
    u, p = ca.SX.sym("u", 6), ca.SX.sym("p", 350)
    blocks = [ca.reshape(p[i * 70 : i * 70 + 42], 7, 6) for i in range(5)]
    torques = [ca.fmin(ca.fmax(b @ (150 * u - p[i * 70 + 42 : i * 70 + 48])
                                + p[i * 70 + 48 : i * 70 + 55], -80), 80)
               for i, b in enumerate(blocks)]
    r = ca.vertcat(*torques)
    return ca.Function("osc_like", [u, p], [r, ca.jacobian(r, u)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small batches, few repeats")
    args = parser.parse_args()
    f = osc_like()
    rng = np.random.default_rng(0)
    sizes, repeats = ((256, 1024), 5) if args.quick else ((256, 1024, 4096, 16384), 20)
    print("| windows | DM path (ms) | buffer path (ms) | ratio | outputs equal |")
    print("|---|---|---|---|---|")
    for n in sizes:
        U, P = rng.uniform(-1, 1, (6, n)), rng.normal(size=(350, n))
        batched = BatchedFunction(f, threads=1)
        m = f.map(n, "serial")
        ref = [np.asarray(o.full()) for o in m.call([ca.DM(U), ca.DM(P)])]
        got = batched(U, P)
        same = all(np.array_equal(a, b) for a, b in zip(got, ref, strict=True))
        t0 = time.perf_counter()
        for _ in range(repeats):
            [np.asarray(o.full()) for o in m.call([ca.DM(U), ca.DM(P)])]
        dm = (time.perf_counter() - t0) / repeats * 1e3
        t0 = time.perf_counter()
        for _ in range(repeats):
            batched(U, P)
        buf = (time.perf_counter() - t0) / repeats * 1e3
        print(f"| {n} | {dm:.2f} | {buf:.2f} | {dm / buf:.1f}x | {same} |")


if __name__ == "__main__":
    main()
