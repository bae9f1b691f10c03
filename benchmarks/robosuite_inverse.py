"""Relabelling time of the OSC inverse on Lift data: the whole law vs the law over its terms.

Collects ``--episodes`` Lift episodes of the scripted expert at each ``--noise`` level
(500 control steps each, about 30 ms per step: the collection dominates the wall time)
or loads saved ``Trajectories`` (``--data a.npz,b.npz``), then relabels every dataset

- ``full``: Gauss-Newton on ``osc_pose_policy()`` (kinematics, mass matrix, bias and the
  operational-space inverses symbolic inside every iteration), no restarts;
- ``terms``: Gauss-Newton on ``osc_pose_policy(terms=True)`` (the goal-independent terms
  computed once per window, inside the timed relabel), no restarts;
- ``terms+restarts``: the domain's ``osc_inverse()`` (``terms`` with Gauss-Newton's
  ``restarts=2``), what ``relabel_osc`` runs.

It prints CPU milliseconds per transition (``time.process_time``, one thread: the figure
does not depend on other load on the machine), the ratio to ``full``, and the share of
windows whose torque residual exceeds 1e-3 Nm (the true command leaves about 1e-5).

    OMP_NUM_THREADS=1 python benchmarks/robosuite_inverse.py --episodes 2 --noise 0,0.3,0.6
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np

import ohio_opt as oo
from ohio_opt.models.osc import osc_pose_policy, policy_params
from ohio_opt.problems.robosuite import (
    GOAL_BOUNDS,
    RobosuiteEnv,
    collect,
    controller_state,
    osc_inverse,
    relabel_osc,
)


def _full_params(trajectories: oo.Trajectories, starts: np.ndarray) -> dict[str, np.ndarray]:
    _, params = policy_params(
        trajectories.substep_states[starts], trajectories.initial_joints[starts]
    )
    return params


def _relabel(name: str, traj: oo.Trajectories, inverse: oo.Inverse) -> oo.HighLevelDataset:
    if name == "full":
        return oo.relabel(traj, inverse, goal_bounds=GOAL_BOUNDS, state_fn=controller_state,
                          params_fn=_full_params, progress=False)
    return relabel_osc(traj, inverse, progress=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--noise", default="0,0.3,0.6")
    parser.add_argument("--data", default=None, help="comma-separated saved Trajectories")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
    if args.data:
        datasets = [oo.Trajectories.load(p) for p in args.data.split(",")]
    else:
        env = RobosuiteEnv("Lift", seed=0)
        datasets = [collect(env, args.episodes, noise=float(n), seed=10 + i)
                    for i, n in enumerate(args.noise.split(","))]
        env.close()
    lo, hi = GOAL_BOUNDS
    inverses = {
        "full": oo.derive_inverse(osc_pose_policy(), method="gauss_newton", lower=lo,
                                  upper=hi, fallback=None),
        "terms": osc_inverse(restarts=0),
        "terms+restarts": osc_inverse(),
    }
    # Build the terms' CasADi function once (cached per process), outside the timings.
    first = datasets[0]
    policy_params(first.substep_states[:1], first.initial_joints[:1], terms=True)
    print("| noise | windows | inverse | ms/transition (CPU) | vs full | residual > 1e-3 |")
    print("|---|---|---|---|---|---|")
    for traj in datasets:
        base = None
        for name, inverse in inverses.items():
            t = time.process_time()
            ds = _relabel(name, traj, inverse)
            ms = (time.process_time() - t) / len(traj) * 1e3
            base = ms if base is None else base
            print(f"| {traj.metadata['noise']} | {len(traj)} | {name} | {ms:.2f} | "
                  f"{base / ms:.1f}x | {np.mean(ds.residual > 1e-3):.3f} |", flush=True)


if __name__ == "__main__":
    main()
