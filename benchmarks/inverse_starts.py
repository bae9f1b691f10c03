"""Gauss-Newton's default start on a saturated unicycle: before and after the multi-start.

    OMP_NUM_THREADS=1 python benchmarks/inverse_starts.py [--windows N] [--repeats R]

The unicycle of ``ohio_opt.models.unicycle`` (state ``(x, y, heading)``) tracks a target
position ``(gx, gy)``: speed ``vmax tanh(k_v |g - p|)``, turn rate ``clip(k_w * heading
error, -wmax, wmax)`` (``fmin``/``fmax``), Euler steps of 0.1 s, horizon 3, goals
recovered from start and end states. N = 10,000 clean windows: start poses anywhere in a
10 m x 10 m field, goals 0.2-2.5 m ahead within 0.7 rad of the heading (the turn rate is
not saturated at the true goal there, so the data determine it). Far from the origin, the
goal zero saturates both speed and turn rate.

- before: the single start of the earlier default (the goal zero, ``multistart="off"``),
  then CEM on the transitions it leaves unconverged, as before;
- after: the defaults (the batched multi-start, then CEM only where that fails).

Printed per configuration: the share of windows whose goal is within 1e-6 (max-abs) of the
true goal (target >= 99.5 %), windows/s on one thread (CPU time of the solve, the fastest
of ``--repeats``; wall time beside it), and the ratio after / before. Run with
``OMP_NUM_THREADS=1``.

Measured (2-core machine, other jobs paused, ``--repeats 3``, 2026-12-25): before 55.66 %
within 1e-6, 412 windows/s, 6,150 rows to CEM, goals up to 2.0e6; after 100.00 %, 11,151
windows/s, no CEM; 27.1x.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

import ohio_opt as oo
from ohio_opt.models import identifiable_windows, unicycle_tracker

HORIZON = 3
GOAL_ATOL = 1e-6


def run(label: str, inv: oo.Inverse, S: np.ndarray, Y: np.ndarray, G: np.ndarray,
        repeats: int) -> float:
    inv.solve(S[:50], Y[:50])  # build and warm up the mapped functions
    cpu, wall = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        res = inv.solve(S, Y)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
    n = len(S)
    right = np.abs(res.goals - G).max(axis=1) <= GOAL_ATOL
    rate = n / min(cpu)
    print(f"{label:<42} {100 * right.mean():7.2f} % {rate:11,.0f} {n / min(wall):11,.0f} "
          f"{100 * res.converged.mean():9.2f} % {int(res.fallback_used.sum()):6d} "
          f"{float(np.abs(res.goals).max()):10.3g}")
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--windows", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    pol, dyn = unicycle_tracker()
    S, G = identifiable_windows(args.windows)
    after = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    before = oo.derive_inverse(pol, dyn, horizon=HORIZON, multistart="off")
    Y = after.forward(S, G)
    print(f"saturated unicycle, horizon {HORIZON}, N = {args.windows:,} clean windows, "
          f"best of {args.repeats} solves")
    print(f"{'':<42} {'goal ok':>9} {'windows/s':>11} {'(wall)':>11} {'converged':>11} "
          f"{'CEM':>6} {'max |goal|':>10}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        slow = run("before: start at zero (multistart='off')", before, S, Y, G,
                   repeats=1)  # tens of seconds: once
        fast = run("after: defaults (batched multi-start)", after, S, Y, G, args.repeats)
    print(f"windows/s after / before: {fast / slow:.1f}x")


if __name__ == "__main__":
    main()
