"""Where the time of an online SAC expert's training step goes (robosuite, one thread).

Runs ``train_sac_expert`` (``problems/robosuite/sac_experts.py``: the paper's network
sizes, batch 100, one update per environment step) for a few short episodes in a scratch
folder, with every component of a step timed in CPU time of the one thread (robust to the
other work on the machine; wall time is printed beside) and reported as milliseconds per
training step, each component's own time (its children's excluded):

- robosuite: MuJoCo physics (``sim.step1`` / ``step2``), the robot's ``control`` (the OSC
  and gripper controllers), observables (``_update_observables`` and
  ``_get_observations``), reward and success checks, the rest of its ``step``, ``reset``;
- ours: the wrapper (``RobosuiteEnv.step`` and its per-substep recorder), the policy's
  action (``SAC.act``), the SAC update (loss forward, backward, Adam, polyak target,
  zero_grad, the rest), the replay buffer (insert, sample) and the episode record, the
  checkpoint and replay-chunk writes, logging and the rest of the loop.

The evaluation episodes (``eval_every`` / ``eval_episodes``, at the expert's 1 in 4 ratio
by default) are timed as their own phase. ``--json PATH`` writes the numbers, and
``--baseline PATH`` prints each component's ratio to such a file written by another
checkout (e.g. main's, run with that checkout on the import path), so before / after
compare like for like. Instrumentation costs a few microseconds per step.

    OMP_NUM_THREADS=1 python benchmarks/robosuite_sac_step.py --json after.json
    OMP_NUM_THREADS=1 python benchmarks/robosuite_sac_step.py --baseline before.json
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import os
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

#: Components in print order: (key, what).
COMPONENTS = [
    ("physics", "robosuite: MuJoCo physics (sim.step1 / step2)"),
    ("controller", "robosuite: robot control (OSC, gripper)"),
    ("observables", "robosuite: observables (update, get)"),
    ("reward", "robosuite: reward, success check"),
    ("robosuite", "robosuite: rest of env.step"),
    ("reset", "robosuite: reset (ours included)"),
    ("wrapper", "ours: RobosuiteEnv.step + recorder"),
    ("act", "ours: policy action (SAC.act)"),
    ("forward", "ours: update, loss forward"),
    ("backward", "ours: update, backward"),
    ("adam", "ours: update, Adam step"),
    ("polyak", "ours: update, polyak target"),
    ("zero_grad", "ours: update, zero_grad"),
    ("update", "ours: update, rest"),
    ("replay_add", "ours: replay insert"),
    ("replay_sample", "ours: replay sample"),
    ("episode", "ours: episode loop, records"),
    ("checkpoint", "ours: checkpoint, replay chunk"),
    ("loop", "ours: logging, curve, rest"),
    ("gc", "Python garbage collection"),
]
UPDATE_PARTS = ("forward", "backward", "adam", "polyak", "zero_grad", "update")


class Clock:
    """Exclusive CPU time per (phase, component) with a stack of open components."""

    def __init__(self) -> None:
        self.own: dict[tuple[str, str], float] = defaultdict(float)
        self.stack: list[list[Any]] = []  # [component, start, children]
        self.phase = "train"

    def gc_callback(self, event: str, info: dict[str, Any]) -> None:
        """Python's garbage collections as their own component."""
        if event == "start":
            self.stack.append(["gc", time.thread_time(), 0.0])
            return
        _, start, children = self.stack.pop()
        spent = time.thread_time() - start
        self.own[(self.phase, "gc")] += spent - children
        if self.stack:
            self.stack[-1][2] += spent

    def wrap(self, fn: Callable[..., Any], name: str) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            start = time.thread_time()
            self.stack.append([name, start, 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                _, start, children = self.stack.pop()
                spent = time.thread_time() - start
                self.own[(self.phase, name)] += spent - children
                if self.stack:
                    self.stack[-1][2] += spent

        return timed

    def wrap_phase(self, fn: Callable[..., Any], phase: str, name: str) -> Callable[..., Any]:
        """``fn`` timed as ``name`` with everything it runs counted in ``phase`` (the
        training phase again once it returns)."""
        timed = self.wrap(fn, name)

        @functools.wraps(fn)
        def in_phase(*args: Any, **kwargs: Any) -> Any:
            self.phase = phase
            try:
                return timed(*args, **kwargs)
            finally:
                self.phase = "train"

        return in_phase


def patch(owner: Any, attr: str, clock: Clock, name: str) -> None:
    setattr(owner, attr, clock.wrap(getattr(owner, attr), name))


def instrument(clock: Clock) -> None:
    """Wrap the classes and functions a training step runs (before anything is built)."""
    import robosuite.robots.fixed_base_robot as fbr

    from ohio_opt.problems.robosuite import env as env_module
    from ohio_opt.problems.robosuite import sac_experts
    from ohio_opt.rl import SAC
    from ohio_opt.rl import base as rl_base

    patch(fbr.FixedBaseRobot, "control", clock, "controller")
    env_cls = env_module.RobosuiteEnv
    patch(env_cls, "step", clock, "wrapper")
    patch(env_cls, "reset", clock, "reset")
    original_init = env_cls.__init__

    def init(self: Any, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        raw = self.robosuite_env
        patch(raw, "step", clock, "robosuite")
        patch(raw.sim, "step1", clock, "physics")
        patch(raw.sim, "step2", clock, "physics")
        for attr in ("_update_observables", "_get_observations"):
            patch(raw, attr, clock, "observables")
        for attr in ("reward", "_check_success"):
            patch(raw, attr, clock, "reward")
        # The recorder wraps the robot's control on reset; time it as the wrapper's (its
        # marker attribute survives functools.wraps, so reset does not wrap it again).
        robot = raw.robots[0]
        robot.control = clock.wrap(robot.control, "wrapper")

    env_cls.__init__ = init  # type: ignore[method-assign]
    patch(SAC, "act", clock, "act")
    patch(SAC, "update_sampled", clock, "update")
    patch(SAC, "_losses", clock, "forward")
    patch(torch.Tensor, "backward", clock, "backward")
    patch(torch.optim.Adam, "step", clock, "adam")
    patch(torch.optim.Optimizer, "zero_grad", clock, "zero_grad")
    patch(rl_base, "polyak_update", clock, "polyak")
    patch(sac_experts, "_episode", clock, "episode")
    patch(sac_experts, "_checkpoint", clock, "checkpoint")
    run_cls = sac_experts._Run
    for attr, name in (("add", "replay_add"), ("sample", "replay_sample")):
        if hasattr(run_cls, attr):  # older checkouts keep these inline in _episode
            patch(run_cls, attr, clock, name)
    sac_experts._evaluate = clock.wrap_phase(sac_experts._evaluate, "eval", "loop")
    sac_experts._open = clock.wrap_phase(sac_experts._open, "setup", "setup")


def measure(args: argparse.Namespace) -> dict[str, Any]:
    from ohio_opt.problems.robosuite import sac_experts

    torch.set_num_threads(1)
    clock = Clock()
    instrument(clock)
    gc.callbacks.append(clock.gc_callback)
    cfg = sac_experts.SACExpertConfig(
        task=args.task, episodes=args.episodes, horizon=args.horizon, seed=args.seed,
        warmup_steps=args.warmup, eval_every=args.eval_every,
        eval_episodes=args.eval_episodes)
    folder = tempfile.mkdtemp(prefix="robosuite_sac_step_", dir=args.dir)
    wall, cpu = time.perf_counter(), time.thread_time()
    timed = clock.wrap(sac_experts.train_sac_expert, "loop")
    timed(cfg, folder, checkpoint_minutes=args.checkpoint_minutes)
    wall, cpu = time.perf_counter() - wall, time.thread_time() - cpu
    steps = cfg.total_episodes * cfg.horizon
    updates = steps - max(cfg.warmup_steps, cfg.batch_size) + 1
    setup = sum(v for (phase, _), v in clock.own.items() if phase == "setup")
    per_step = {phase: {k: 1e3 * clock.own.get((phase, k), 0.0) / steps
                        for k, _ in COMPONENTS} for phase in ("train", "eval")}
    return {"task": args.task, "steps": steps, "updates": updates,
            "horizon": cfg.horizon, "episodes": cfg.total_episodes,
            "eval_steps": (cfg.total_episodes // cfg.eval_every * cfg.eval_episodes
                           * cfg.horizon) if cfg.eval_every else 0,
            "wall_s": wall, "cpu_s": cpu, "setup_cpu_s": setup,
            "ms_per_step": per_step, "load": os.getloadavg()[0]}


def report(out: dict[str, Any], base: dict[str, Any] | None) -> None:
    steps, updates = out["steps"], out["updates"]
    print(f"\n{out['task']}: {out['episodes']} episodes x {out['horizon']} steps "
          f"({steps} training steps, {updates} updates, {out['eval_steps']} evaluation "
          f"steps); cpu {out['cpu_s']:.1f} s (setup {out['setup_cpu_s']:.1f} s), wall "
          f"{out['wall_s']:.1f} s, load {out['load']:.1f}\n")
    head = "| component | ms / training step (cpu) | eval phase |"
    rule = "|---|---:|---:|"
    if base is not None:
        head += " before | ratio |"
        rule += "---:|---:|"
    print(head)
    print(rule)
    totals = {}
    for phase_name in ("train", "eval"):
        totals[phase_name] = sum(out["ms_per_step"][phase_name].values())

    def merged(d: dict[str, float]) -> dict[str, float]:
        # Checkouts without _Run.add / sample count them in the episode loop.
        m = dict(d)
        m["episode"] = m["episode"] + m.pop("replay_add") + m.pop("replay_sample")
        return m

    rows = [(k, label) for k, label in COMPONENTS]
    for key, label in rows:
        now = out["ms_per_step"]["train"][key]
        ev = out["ms_per_step"]["eval"][key]
        line = f"| {label} | {now:.3f} | {ev:.3f} |"
        if base is not None:
            if key in ("replay_add", "replay_sample", "episode"):
                if key != "episode":
                    line += " | |"
                else:
                    b = merged(base["ms_per_step"]["train"])["episode"]
                    n = merged(out["ms_per_step"]["train"])["episode"]
                    line += f" {b:.3f} (with replay) | {b / n:.2f}x (with replay) |"
            else:
                b = base["ms_per_step"]["train"].get(key, 0.0)
                line += f" {b:.3f} | {b / now:.2f}x |" if now > 0 else f" {b:.3f} | |"
        print(line)

    def group(d: dict[str, float], keys: tuple[str, ...]) -> float:
        return sum(d.get(k, 0.0) for k in keys)

    env_keys = ("physics", "controller", "observables", "reward", "robosuite", "reset")
    summary = [("robosuite total", env_keys), ("SAC update total", UPDATE_PARTS),
               ("ours without the update", ("wrapper", "act", "replay_add", "replay_sample",
                                            "episode", "checkpoint", "loop")),
               ("garbage collection", ("gc",)),
               ("all", tuple(k for k, _ in COMPONENTS))]
    for label, keys in summary:
        t = out["ms_per_step"]["train"]
        e = out["ms_per_step"]["eval"]
        line = f"| **{label}** | {group(t, keys):.3f} | {group(e, keys):.3f} |"
        if base is not None:
            b = group(base["ms_per_step"]["train"], keys)
            line += f" {b:.3f} | {b / group(t, keys):.2f}x |"
        print(line)
    if base is not None:
        for phase_name in ("train", "eval"):
            b = sum(base["ms_per_step"][phase_name].values())
            print(f"\n{phase_name}: {b:.2f} -> {totals[phase_name]:.2f} ms per training "
                  f"step ({b / totals[phase_name]:.2f}x)")
        b_all = sum(sum(v.values()) for v in base["ms_per_step"].values())
        n_all = sum(totals.values())
        print(f"training with evaluation: {b_all:.2f} -> {n_all:.2f} ms per training step "
              f"({b_all / n_all:.2f}x); whole run cpu {base['cpu_s']:.1f} -> "
              f"{out['cpu_s']:.1f} s")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="Door", choices=("Lift", "Door"))
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--horizon", type=int, default=500)
    p.add_argument("--warmup", type=int, default=100,
                   help="random-command steps before the first update (the expert's 5,000 "
                        "would leave the short run without updates)")
    p.add_argument("--eval-every", type=int, default=4)
    p.add_argument("--eval-episodes", type=int, default=1)
    p.add_argument("--checkpoint-minutes", type=float, default=0.0,
                   help="0: a checkpoint after every episode (the expert's default is 5 "
                        "minutes, about every 30 episodes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dir", default=None, help="parent of the scratch folder")
    p.add_argument("--json", default=None, help="write the numbers here")
    p.add_argument("--baseline", default=None, help="a --json file to compare with")
    p.add_argument("--quick", action="store_true", help="2 episodes of 100 steps")
    args = p.parse_args()
    if args.quick:
        args.episodes, args.horizon, args.warmup, args.eval_every = 2, 100, 50, 2
    out = measure(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    base = None
    if args.baseline:
        with open(args.baseline) as f:
            base = json.load(f)
        keys = ("task", "steps", "updates", "horizon", "episodes", "eval_steps")
        if any(base[k] != out[k] for k in keys):
            raise SystemExit(f"{args.baseline} measured another run "
                             f"({ {k: base[k] for k in keys} }); rerun it with this run's "
                             f"settings ({ {k: out[k] for k in keys} }) to compare.")
    report(out, base)


if __name__ == "__main__":
    main()
