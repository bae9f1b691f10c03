"""Online SAC fine-tuning throughput: one environment against vectorised ones.

Vehicle routing NYC Brooklyn (OHIO: goal shares through the rebalancing LP, GCN, width
256, batch 100) and supply chain 1W3S (OHIO SAC through the LP, MPNN, width 256, batch
100), fine-tuning as the paper's schedule does (an offline dataset mixed into each batch,
half at the start; here random-action transitions of the same environment, since the
speed does not depend on what they hold), with the actor learning (as in all but the
first 200 of the schedule's 3,000 episodes). Run side by side in one process:

- ``1 env``: ``SAC.train_online`` on the single environment (the loop before vector envs);
- ``N envs``: gymnasium ``SyncVectorEnv`` over N copies (``make_vector_env`` /
  ``online_vector_env``), one forward pass for all, the paper's update-to-data ratio
  (one update per transition);
- ``N envs, larger batch``: ``updates_per_step=0.25, online_batch_size=200``: a quarter
  of the updates, each on twice the batch (half the sampled transitions per env step);
- the same with ``torch.set_num_threads(2)`` (both cores; on a machine shared with other
  work this measures the contention as much as the threads).

Printed per row: env steps/s (timed after the rounds that fill the replay to a batch), the
ratio to ``1 env``, and the projected wall time of the paper's 3,000-episode schedule
(vehicle routing: 20-step episodes, 60,000 env steps; supply chain: 30-step episodes).
Then the cost of one update at batch 100, 200 and 400 (does a larger batch make a
sampled transition cheaper?) on 1 and 2 threads. ``--learning`` also trains OHIO SAC
from scratch on NYC for ``--learning-episodes`` episodes (default 104, a multiple of 8)
with one env, 8 envs and 8 envs with the larger batch, for ``--seeds`` seeds, and prints
the training returns of the last 20 episodes and the deterministic policy's profit on 10
evaluation episodes, mean ± std over seeds.

    python benchmarks/online_sac.py               # both domains, width 256
    python benchmarks/online_sac.py --quick       # width 32, 1 / 4 envs, vehicle routing
    python benchmarks/online_sac.py --learning    # and the learning check
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ohio_opt.rl import SAC, FineTuneSchedule, NetworkConfig  # noqa: E402

SCHEDULE_EPISODES = 3000
LARGER_BATCH = {"updates_per_step": 0.25, "online_batch_size": 200}


def rebuild(sac: SAC, **overrides: Any) -> SAC:
    """The same learner with config fields replaced (fresh weights from the same seed)."""
    cfg = dataclasses.replace(sac.config, **overrides)
    out = SAC(cfg, sac.observation_shape, sac.action_shape, graph=sac.graph,
              action_edges=sac.action_edges)
    out.normalizer.load_state_dict(sac.normalizer.state_dict())
    return out


def random_transitions(envs: Any, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Transitions of uniform random actions in a vector env (the offline share)."""
    rng = np.random.default_rng(seed)
    space = envs.single_action_space
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (
        "observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    for r in range(max(1, episodes // envs.num_envs)):
        obs, _ = envs.reset(seed=seed + 1000 * r)
        done = np.zeros(envs.num_envs, bool)
        while not done.any():
            a = rng.uniform(space.low, space.high, (envs.num_envs, *space.shape))
            nxt, rew, term, trunc, _ = envs.step(a)
            for k, v in zip(cols, (obs, a, rew, nxt, term, trunc), strict=True):
                cols[k].append(np.asarray(v))
            obs, done = nxt, term | trunc
    return {k: np.concatenate(v).astype(np.float32 if k not in ("terminals", "timeouts")
                                        else bool) for k, v in cols.items()}


def steps_per_second(sac: SAC, env: Any, offline: dict, rounds: int, horizon: int
                     ) -> tuple[float, float]:
    """Env steps/s of ``train_online`` over ``rounds`` rounds after untimed ones that fill
    the replay to a batch (learning starts there), and the updates per env step timed."""
    n = getattr(env, "num_envs", 1)
    batch = sac.config.online_batch_size or sac.config.batch_size
    warm = -(-batch // (n * horizon))
    marks: list[tuple[float, int]] = []

    def mark(episode: int, _: float) -> None:
        if episode % n == n - 1:
            marks.append((time.perf_counter(), sac.total_updates))

    sac.train_online(env, n * (rounds + warm), offline_dataset=offline, seed=0,
                     progress=False, callback=mark)
    (t0, u0), (t1, u1) = marks[warm - 1], marks[-1]
    steps = rounds * n * horizon
    return steps / (t1 - t0), (u1 - u0) / steps


def table(domain: str, horizon: int, base: SAC, make: Callable[[SAC, int], Any],
          envs: list[int], steps: int, threads2: bool) -> None:
    offline = random_transitions(make(base, 4), 8, 123)
    schedule = FineTuneSchedule(critic_only_episodes=0, offline_ratio_start=0.5,
                                offline_ratio_end=0.0, offline_decay_episodes=SCHEDULE_EPISODES)
    def name(n: int) -> str:
        return f"{n} env{'s' if n > 1 else ''}"

    rows: list[tuple[str, int, dict[str, Any], int]] = [(name(n), n, {}, 1) for n in envs]
    big = max(envs)
    rows.append((f"{name(big)}, larger batch (0.25 x 200)", big, LARGER_BATCH, 1))
    if threads2:
        rows += [(f"{name(n)}, 2 threads", n, {}, 2) for n in sorted({1, big})]
    sched_steps = SCHEDULE_EPISODES * horizon
    print(f"\n## {domain}: SAC fine-tuning, {base.config.network.hidden_dims[0]} wide, "
          f"batch {base.config.batch_size}, {horizon}-step episodes\n")
    print("| run | env steps/s | updates / env step | vs 1 env | 3,000 episodes |")
    print("|---|---:|---:|---:|---:|")
    ref = None
    for label, n, overrides, threads in rows:
        torch.set_num_threads(threads)
        sac = rebuild(base, schedule=schedule, **overrides)
        env = make(sac, n) if n > 1 else make(sac, 0)
        rounds = max(1, -(-steps // (n * horizon)))
        rate, utd = steps_per_second(sac, env, offline, rounds, horizon)
        ref = rate if ref is None else ref
        hours = sched_steps / rate / 3600
        print(f"| {label} | {rate:.2f} | {utd:.2f} | {rate / ref:.2f}x | {hours:.2f} h |",
              flush=True)
    torch.set_num_threads(1)


def update_costs(domain: str, base: SAC, repeats: int, threads2: bool) -> None:
    """Milliseconds per update at batch 100 / 200 / 400 (the same replay, random data):
    whether a larger batch makes a sampled transition cheaper, and 1 vs 2 threads."""
    from ohio_opt.rl.sac import _Replay

    rng = np.random.default_rng(0)
    replay = _Replay(1000, base.observation_shape, base.action_shape)
    n = 1000
    replay.add_batch(rng.random((n, *base.observation_shape)),
                     rng.uniform(-1, 1, (n, *base.action_shape)), rng.random(n),
                     rng.random((n, *base.observation_shape)), np.zeros(n, bool))
    sac = rebuild(base)
    print(f"\n{domain}: ms per update (critics, actor; {repeats} timed)\n")
    print("| threads | batch 100 | batch 200 | batch 400 | per 100 transitions at 400 "
          "vs at 100 |")
    print("|---|---:|---:|---:|---:|")
    for threads in ([1, 2] if threads2 else [1]):
        torch.set_num_threads(threads)
        ms = []
        for size in (100, 200, 400):
            sac._online_update(replay, None, 0.0, size)
            t = time.perf_counter()
            for _ in range(repeats):
                sac._online_update(replay, None, 0.0, size)
            ms.append(1e3 * (time.perf_counter() - t) / repeats)
        print(f"| {threads} | {ms[0]:.1f} | {ms[1]:.1f} | {ms[2]:.1f} | "
              f"{ms[2] / 4 / ms[0]:.2f} |", flush=True)
    torch.set_num_threads(1)


def vehicle_routing(width: int, envs: list[int], steps: int, threads2: bool) -> None:
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        make_env,
        make_sac,
        make_vector_env,
    )
    from ohio_opt.problems.vehicle_routing.collect import collect, node_features
    from ohio_opt.problems.vehicle_routing.scenario import load_scenario

    sc = load_scenario("nyc_brooklyn")
    base = make_sac(sc, 0, settings=AgentSettings(hidden=width))
    base.normalizer.fit(node_features(collect(sc, "PROP", 1, seed=5).observations,
                                      sc.n_regions))

    def make(sac: SAC, n: int) -> Any:
        return make_env("OHIO", sc, sac) if n == 0 else make_vector_env("OHIO", sc, sac, n)

    table("vehicle routing NYC Brooklyn, OHIO", 20, base, make, envs, steps, threads2)
    update_costs("vehicle routing NYC Brooklyn, OHIO", base, max(3, steps // 40), threads2)


def supply_chain(width: int, envs: list[int], steps: int, threads2: bool) -> None:
    from ohio_opt.problems.supply_chain import agents as sca
    from ohio_opt.problems.supply_chain.controller import LPController
    from ohio_opt.problems.supply_chain.env import get_config

    c = get_config("1W3S")
    net = NetworkConfig(encoder="mpnn", hidden_dims=(width, width), graph_hidden_dim=width)
    base = sca.make_sac(c, net, 0, warmup_steps=300, replay_capacity=100_000,
                        grad_clip_norm=10.0)
    base.normalizer.fit(sca.random_observations(c, 4, 10_000, LPController(c)))

    def make(sac: SAC, n: int) -> Any:
        return (sca.online_env(c, sac, True) if n == 0
                else sca.online_vector_env(c, sac, True, n))

    table("supply chain 1W3S, OHIO", c.episode_length, base, make, envs, steps, threads2)
    update_costs("supply chain 1W3S, OHIO", base, max(3, steps // 40), threads2)


def learning(width: int, episodes: int, seeds: int) -> None:
    from ohio_opt.problems.vehicle_routing.agents import (
        AgentSettings,
        agent_returns,
        make_env,
        make_sac,
        make_vector_env,
    )
    from ohio_opt.problems.vehicle_routing.collect import SEED_STRIDE, collect, node_features
    from ohio_opt.problems.vehicle_routing.scenario import load_scenario

    sc = load_scenario("nyc_brooklyn")
    features = node_features(collect(sc, "PROP", 4, seed=5).observations, sc.n_regions)
    runs = [("1 env", 0, {}), ("8 envs", 8, {}),
            ("8 envs, larger batch (0.25 x 200)", 8, LARGER_BATCH)]
    print(f"\n## Learning: OHIO SAC from scratch on NYC Brooklyn, {episodes} episodes, "
          f"width {width}, {seeds} seeds (mean ± std over seeds)\n")
    print("| run | last 20 training episodes | deterministic policy, 10 episodes | "
          "wall |")
    print("|---|---:|---:|---:|")
    for label, n, overrides in runs:
        last, final, wall = [], [], []
        for seed in range(seeds):
            sac = rebuild(make_sac(sc, seed, settings=AgentSettings(hidden=width)),
                          **overrides)
            sac.normalizer.fit(features)
            env = make_env("OHIO", sc, sac) if n == 0 else make_vector_env("OHIO", sc, sac, n)
            t = time.perf_counter()
            returns = sac.train_online(env, episodes, seed=seed * SEED_STRIDE + 1,
                                       progress=False)
            wall.append(time.perf_counter() - t)
            last.append(float(np.mean(returns[-20:])))
            final.append(float(agent_returns("OHIO", sac, sc, 10, 100 + seed).mean()))
        print(f"| {label} | {np.mean(last):.0f} ± {np.std(last):.0f} | "
              f"{np.mean(final):.0f} ± {np.std(final):.0f} | {np.mean(wall):.0f} s |",
              flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--width", type=int, default=None)
    parser.add_argument("--envs", type=int, nargs="+", default=None)
    parser.add_argument("--steps", type=int, default=None,
                        help="timed env steps per row (default 320, quick 80)")
    parser.add_argument("--domains", nargs="+", default=None,
                        choices=["vehicle_routing", "supply_chain"])
    parser.add_argument("--no-threads", action="store_true",
                        help="leave out the 2-thread rows")
    parser.add_argument("--learning", action="store_true")
    parser.add_argument("--learning-episodes", type=int, default=104,
                        help="a multiple of 8 (default 104)")
    parser.add_argument("--learning-width", type=int, default=64)
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    width = args.width or (32 if args.quick else 256)
    envs = args.envs or ([1, 4] if args.quick else [1, 4, 8, 16])
    steps = args.steps or (80 if args.quick else 320)
    domains = args.domains or (["vehicle_routing"] if args.quick
                               else ["vehicle_routing", "supply_chain"])
    threads2 = not (args.no_threads or args.quick)
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f}")
    if "vehicle_routing" in domains:
        vehicle_routing(width, envs, steps, threads2)
    if "supply_chain" in domains:
        supply_chain(width, envs, steps, threads2)
    if args.learning:
        learning(args.learning_width, 16 if args.quick else args.learning_episodes,
                 1 if args.quick else args.seeds)


if __name__ == "__main__":
    main()
