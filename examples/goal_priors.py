"""Goal priors, the trajectory-level inverse and confidence weighting, measured.

Part 1, the linear LQR of ``examples/linear_lqr.py`` (a double integrator under a
one-step goal-conditioned LQR: one input, two goal components, so each transition
determines the goal only up to a line). The true goals are known, so the goal error is
measured directly, on evaluation episodes; the prior weight ``W`` and the temporal weight
``lambda`` are chosen on separate held-out episodes (the goal error there).

- A. The demo's behaviour (goals uniform in the box, independent of the state): the
  least-norm goal against priors toward the window's start or end state.
- B. Local goals (each goal the current state plus a uniform offset of at most 0.5, as a
  high-level policy that steps ahead): the same columns.
- C. Local goals held for 5 steps with noisy logged next states (std 0.05): the
  trajectory-level inverse (temporal prior), alone and with the start-state prior.

Part 2 (``--reacher``), dm_control's reacher, the E2E dataset (the scripted flat PD
expert with action noise 0.5, so OHIO's analytic inverse fits the noise of every
5-step window exactly): OHIO BC (the analytic inverse) with (a) no prior, (b) a prior
toward the observed end state ``x_5``, (c) the temporal prior, (d) the prior of (b) (at
least the grid's smallest positive weight, so that the noise variance can be estimated)
with confidence weighting (BC batches drawn in proportion to
``HighLevelDataset.confidence_weights()``),
and End-to-End BC on the raw actions beside. ``W`` and ``lambda`` are chosen on held-out
episodes of the same expert by the teacher-forced action error (the LQR's actions under
the recovered goal at the window's observed states against the logged actions), never on
returns. Scores are ``100 x return / dataset return``, mean over seeds (std over all
evaluation episodes), as in ``examples/reacher.py``.

Measured (the tables and what helped): ``results/goal_priors/README.md``.

    python examples/goal_priors.py                     # part 1 (seconds)
    python examples/goal_priors.py --reacher           # and part 2, reduced sizes
    python examples/goal_priors.py --reacher --episodes 250 --eval-episodes 30 \\
        --bc-steps 5000 --rows E2E E2E-10C E2E-10S    # the paper's sizes (hours on 2 cores)
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

import ohio_opt as oo
from ohio_opt.errors import IdentifiabilityWarning
from ohio_opt.problems.linear import DT, SETTINGS, LQRSetting, collect, controller
from ohio_opt.problems.linear.domain import gains

W_GRID = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
LAMBDA_GRID = (0.01, 0.1, 1.0, 10.0)
# The reacher's 5-step map shrinks the goal (median |goal - x_0| 2.4 against state offsets
# of 0.06 to 1.9), so its weights live on a finer scale; 0 lets held-out data refuse one.
REACHER_W_GRID = (0.0, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1)
REACHER_LAMBDA_GRID = (0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)


# --------------------------------------------------------------------------- part 1


def collect_local(setting: LQRSetting, episodes: int, steps: int, seed: int,
                  offset: float = 0.5, hold: int = 1, noise: float = 0.0) -> oo.Trajectories:
    """The LQR tracking local goals: every ``hold`` steps ``u = s + U(-offset, offset)^2``.

    ``noise`` is the std of Gaussian noise on the logged next states (a sensor).
    """
    rng = np.random.default_rng(seed)
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[DT * DT / 2], [DT]])
    K = gains(setting)[0]
    s = rng.uniform(-2, 2, (episodes, 2))
    u = s.copy()
    rows: dict[str, list[np.ndarray]] = {"o": [], "a": [], "n": [], "g": []}
    for t in range(steps):
        if t % hold == 0:
            u = s + rng.uniform(-offset, offset, (episodes, 2))
        a = (s - u) @ K.T
        nxt = s @ A.T + a @ B.T
        for key, v in zip("oang", (s, a, nxt + rng.normal(0, noise, nxt.shape), u),
                          strict=True):
            rows[key].append(v)
        s = nxt
    f = {k: np.stack(v, axis=1).reshape(episodes * steps, -1) for k, v in rows.items()}
    timeouts = np.zeros(episodes * steps, dtype=bool)
    timeouts[steps - 1 :: steps] = True
    return oo.Trajectories(observations=f["o"], actions=f["a"], rewards=-f["o"][:, 0] ** 2,
                           terminals=np.zeros_like(timeouts), timeouts=timeouts,
                           next_observations=f["n"], true_goals=f["g"])


def goal_error(data: oo.Trajectories, inverse: oo.Inverse, **kwargs: Any) -> float:
    """Mean |recovered goal - true goal| over the windows of ``data``."""
    high = oo.relabel(data, inverse, progress=False, **kwargs)
    true = data["true_goals"][high["start_index"]]
    return float(np.mean(np.linalg.norm(high["goals"] - true, axis=1)))


def choose(heldout: oo.Trajectories, inverse: oo.Inverse, grid: tuple[float, ...],
           make: Callable[[float], dict[str, Any]]) -> float:
    """The grid value with the least goal error on the held-out episodes."""
    errors = [goal_error(heldout, inverse, **make(v)) for v in grid]
    return grid[int(np.argmin(errors))]


def start_prior(w: dict[str, Any]) -> np.ndarray:
    return w["states"]


def end_prior(w: dict[str, Any]) -> np.ndarray:
    return w["targets"]


def linear_part(episodes: int, steps: int) -> None:
    warnings.simplefilter("ignore", IdentifiabilityWarning)
    print("## Part 1: the linear LQR (one input, two goal components)\n")
    print("Mean |goal - true goal| on evaluation episodes; W and lambda chosen on held-out "
          "episodes.\n")
    sections = {
        "A. uniform goals (the demo's data)":
            lambda st, seed: collect(st, episodes=episodes, steps=steps, seed=seed),
        "B. local goals (state + U(+-0.5))":
            lambda st, seed: collect_local(st, episodes, steps, seed),
    }
    for title, make_data in sections.items():
        print(f"### {title}")
        print("| setting | least-norm | prior: start state (W) | prior: end state (W) |")
        print("|---|---|---|---|")
        for setting in SETTINGS[::2]:
            pols, dyn = controller(setting)
            inv = oo.derive_inverse(pols[0], dyn)
            held, test = make_data(setting, 0), make_data(setting, 1)
            cells = [f"{goal_error(test, inv):.3f}"]
            for prior in (start_prior, end_prior):
                w = choose(held, inv, W_GRID, lambda v, p=prior: {"prior": p,
                                                                  "prior_weight": v})
                err = goal_error(test, inv, prior=prior, prior_weight=w)
                cells.append(f"{err:.3f} ({w:g})")
            print(f"| {setting.label} | " + " | ".join(cells) + " |")
        print()
    print("### C. local goals held 5 steps, noisy next states (std 0.05)")
    print("| setting | least-norm | temporal (lambda) | start-state prior (W) | "
          "both (lambda, W) |")
    print("|---|---|---|---|---|")
    for setting in SETTINGS[::2]:
        pols, dyn = controller(setting)
        inv = oo.derive_inverse(pols[0], dyn)

        def data(seed: int, st: LQRSetting = setting) -> oo.Trajectories:
            return collect_local(st, episodes, steps, seed, offset=2.0, hold=5, noise=0.05)

        held, test = data(0), data(1)
        lam = choose(held, inv, LAMBDA_GRID, lambda v: {"temporal_prior": v})
        w = choose(held, inv, W_GRID, lambda v: {"prior": start_prior, "prior_weight": v})
        lam_w = choose(held, inv, LAMBDA_GRID, lambda v, w=w: {
            "temporal_prior": v, "prior": start_prior, "prior_weight": w})
        both = goal_error(test, inv, temporal_prior=lam_w, prior=start_prior, prior_weight=w)
        print(f"| {setting.label} | {goal_error(test, inv):.3f} | "
              f"{goal_error(test, inv, temporal_prior=lam):.3f} ({lam:g}) | "
              f"{goal_error(test, inv, prior=start_prior, prior_weight=w):.3f} ({w:g}) | "
              f"{both:.3f} ({lam_w:g}, {w:g}) |")
    print()


# --------------------------------------------------------------------------- part 2


def reacher_part(args: argparse.Namespace) -> None:
    import torch

    from ohio_opt.problems.reacher import GOAL_BOUNDS, controller_state, reacher_inverse
    from ohio_opt.problems.reacher.collect import collect as collect_reacher
    from ohio_opt.problems.reacher.collect import deploy, episode_returns, episode_seeds
    from ohio_opt.problems.reacher.experiment import (
        EVAL_SEED_OFFSET,
        TableConfig,
        collect_dataset,
        controller_for_row,
        flat_policy,
        goal_offsets,
        goal_policy,
        policy_features,
    )
    from ohio_opt.problems.reacher.experts import (
        E2E_ACTION_NOISE,
        flat_agent,
        flat_expert,
        lqr_agent,
    )
    from ohio_opt.rl import BC, BCConfig

    torch.set_num_threads(1)
    warnings.simplefilter("ignore", IdentifiabilityWarning)
    print(f"## Part 2: reacher, E2E data ({args.episodes} episodes, {args.heldout} held-out "
          f"for W and lambda, {args.eval_episodes} evaluation episodes per seed, seeds "
          f"{args.seeds}, BC {args.bc_steps} updates)\n")
    t_start = time.perf_counter()
    traj = collect_dataset(TableConfig(episodes=args.episodes), "E2E")
    # Held-out episodes: the same expert, another seed stream (neither data nor evaluation).
    held = collect_reacher(flat_expert(action_noise=E2E_ACTION_NOISE, seed=777),
                           args.heldout, seed=777)
    reference = float(np.mean(episode_returns(traj)))
    print(f"(collected in {time.perf_counter() - t_start:.0f} s; dataset return "
          f"{reference:.1f})\n")

    def relabel(data: oo.Trajectories, ri: Any, **kwargs: Any) -> oo.HighLevelDataset:
        def params_fn(tr: oo.Trajectories, starts: np.ndarray) -> dict[str, np.ndarray]:
            return ri.params(controller_state(tr.observations[starts]))

        return oo.relabel(data, ri.inverse, stride=ri.lqr.horizon, goal_bounds=GOAL_BOUNDS,
                          state_fn=controller_state, params_fn=params_fn, progress=False,
                          **kwargs)

    def action_error(data: oo.Trajectories, ri: Any, **kwargs: Any) -> float:
        """Teacher-forced: the LQR's actions under the goal at the window's observed
        states against the logged (noisy) actions, mean squared."""
        high = relabel(data, ri, **kwargs)
        starts = high["start_index"]
        T = ri.lqr.horizon
        x0 = controller_state(data.observations[starts])
        params = ri.params(x0)
        err = 0.0
        for t in range(T):
            x_t = controller_state(data.observations[starts + t])
            a = np.clip(np.einsum("nij,nj->ni", params[f"K{t}"], x_t - high["goals"]),
                        -1.0, 1.0)
            err += float(np.mean((a - data.actions[starts + t]) ** 2))
        return err / T

    def train(obs: np.ndarray, acts: np.ndarray, seed: int, weights: Any = None) -> Any:
        feats = policy_features(obs)
        data = {"observations": feats, "actions": np.clip(acts, -1, 1)}  # all BC reads
        bc = BC(BCConfig(seed=seed, batch_size=256, log_interval=args.bc_steps),
                observation_shape=feats.shape[1:], action_shape=acts.shape[1:])
        bc.fit(data, args.bc_steps, progress=False, sample_weights=weights)
        return bc

    for row in args.rows:
        lqr = controller_for_row(row)
        ri = reacher_inverse("analytic", lqr)
        w_end = min(REACHER_W_GRID, key=lambda v: action_error(
            held, ri, **({} if v == 0 else {"prior": end_prior, "prior_weight": v})))
        lam = min(REACHER_LAMBDA_GRID, key=lambda v: action_error(
            held, ri, **({} if v == 0 else {"temporal_prior": v})))
        prior_kw = {} if w_end == 0 else {"prior": end_prior, "prior_weight": w_end}
        temporal_kw = {} if lam == 0 else {"temporal_prior": lam}
        chosen = {"none": action_error(held, ri),
                  f"end-state prior W={w_end:g}": action_error(held, ri, **prior_kw),
                  f"temporal lambda={lam:g}": action_error(held, ri, **temporal_kw)}
        print(f"### {row}: held-out teacher-forced action error (MSE) of the chosen "
              f"settings: " + ", ".join(f"{k} {v:.4f}" for k, v in chosen.items()))
        variants = {
            "(a) no prior": relabel(traj, ri),
            f"(b) prior -> x_5 (W={w_end:g})": relabel(traj, ri, **prior_kw),
            f"(c) temporal (lambda={lam:g})": relabel(traj, ri, **temporal_kw),
        }
        # Confidence weights need a noise variance, which an exact fit (no prior: 4
        # targets, 4 goal components) leaves undetermined: (d) keeps a prior of at least
        # the grid's smallest positive weight.
        w_d = max(w_end, REACHER_W_GRID[1])
        variants[f"(d) prior (W={w_d:g}) + confidence weights"] = (
            variants[f"(b) prior -> x_5 (W={w_end:g})"] if w_d == w_end
            else relabel(traj, ri, prior=end_prior, prior_weight=w_d))
        scores: dict[str, list[np.ndarray]] = {k: [] for k in (*variants, "End-to-End BC")}
        for seed in args.seeds:
            eval_seeds = episode_seeds(args.eval_episodes, EVAL_SEED_OFFSET + seed)
            for name, ds in variants.items():
                weights = ds.confidence_weights() if name.startswith("(d)") else None
                bc = train(ds.observations, goal_offsets(ds), seed, weights)
                ret = deploy(lqr_agent(goal_policy(bc), lqr), eval_seeds).returns
                scores[name].append(100.0 * ret / reference)
            bc = train(traj.observations, traj.actions, seed)
            ret = deploy(flat_agent(flat_policy(bc)), eval_seeds).returns
            scores["End-to-End BC"].append(100.0 * ret / reference)
            print(f"  (seed {seed} done, {time.perf_counter() - t_start:.0f} s)")
        print(f"| {row} | score (mean over seeds ± std over episodes) | per seed | "
              f"standard error |")
        print("|---|---|---|---|")
        for name, per_seed in scores.items():
            allep = np.concatenate(per_seed)
            means = [float(np.mean(s)) for s in per_seed]
            print(f"| {name} | {np.mean(means):.1f} ± {np.std(allep):.1f} | "
                  + ", ".join(f"{m:.1f}" for m in means)
                  + f" | {np.std(allep) / np.sqrt(allep.size):.1f} |")
        print()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=30,
                        help="part 1: episodes per split; part 2: episodes of the dataset")
    parser.add_argument("--steps", type=int, default=40, help="part 1: steps per episode")
    parser.add_argument("--reacher", action="store_true", help="run part 2 as well")
    parser.add_argument("--heldout", type=int, default=10)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--bc-steps", type=int, default=2000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--rows", nargs="+", default=["E2E"],
                        choices=["E2E", "E2E-10C", "E2E-10S"])
    args = parser.parse_args(argv)
    linear_part(args.episodes, args.steps)
    if args.reacher:
        reacher_part(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
