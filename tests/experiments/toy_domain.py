"""A tiny domain for the runner's tests: seconds per grid, deterministic scores.

Each cell "trains" for ``updates`` steps, one checkpoint file per step in its
``checkpoint_dir`` (so an interrupted cell resumes where it stopped), on a "dataset" built
once per row through ``context.shared``, and scores ``episodes`` evaluation episodes drawn
from a generator seeded by the cell. Options steer the failure modes the tests need:
``fail=True`` raises, ``die_at=K`` ends the process at step K once (while a marker file
named by ``marker`` exists), ``sleep`` slows each step; ``report_threads=True`` imports
torch in the cell and records the threads it runs on (torch's, CasADi's batched maps',
``OMP_NUM_THREADS``) in the metrics.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from ohio_opt.experiments import CellOutcome, Domain, Preset
from ohio_opt.experiments.claims import above, check
from ohio_opt.problems.paper import PaperCell

PAPER = {("easy", "OHIO BC"): PaperCell(98.0, 2.0), ("easy", "E2E BC"): PaperCell(90.0, 5.0),
         ("hard", "OHIO BC"): PaperCell(80.0, 10.0)}
BUILDS_FILE = "builds.txt"


class ToyDomain(Domain):
    name = "toy"
    paper_table = PAPER
    rows = ("easy", "hard")
    columns = ("OHIO BC", "E2E BC")
    presets = {"quick": Preset("quick", {"updates": 3, "episodes": 4, "width": 8},
                               seeds=(0, 1)),
               "paper": Preset("paper", {"updates": 5, "episodes": 6, "width": 64},
                               seeds=(0, 1, 2))}
    normalisation = "Normalised score 100 × return / 50."
    spread = "seeds"

    def grid(self, preset, seeds):
        return [self.cell(r, c, c.split()[0], "BC", s, preset)
                for r in self.rows for c in self.columns for s in seeds]

    def run_cell(self, cell, context):
        opts = dict(cell.options)
        if opts.get("fail"):
            raise RuntimeError(f"cell {cell.id} was told to fail")
        data = context.shared(("data", cell.dataset), lambda: _build(context, cell.dataset))
        ck = context.checkpoint_dir / "progress.json"
        context.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        done = json.loads(ck.read_text())["step"] if ck.exists() else 0
        resumed_from = done
        while done < context.budget["updates"]:
            if opts.get("die_at") == done and Path(opts["marker"]).exists():
                Path(opts["marker"]).unlink()
                os._exit(3)
            time.sleep(float(opts.get("sleep", 0.0)))
            done += 1
            ck.write_text(json.dumps({"step": done}))
        metrics = {"resumed_from": resumed_from, "pid": os.getpid()}
        if opts.get("report_threads"):
            import torch

            from ohio_opt._batch import default_threads

            metrics.update(torch_threads=torch.get_num_threads(),
                           casadi_threads=default_threads(),
                           omp_num_threads=os.environ.get("OMP_NUM_THREADS"))
        rng = np.random.default_rng([cell.seed, len(cell.dataset), len(cell.column)])
        base = 49.0 if cell.column.startswith("OHIO") else 45.0
        scores = base + data["offset"] + rng.normal(0.0, 1.0, context.budget["episodes"])
        return CellOutcome(scores=scores, reference=50.0, metrics=metrics,
                           budget={"updates": done})

    def claims(self, table):
        return [check("OHIO beats E2E on easy",
                      lambda f: above(f.get("easy", "OHIO BC"), f.get("easy", "E2E BC")),
                      table, self.paper_table)]

    def views(self):
        def gap(table):  # one line per row: OHIO BC minus E2E BC
            lines = ["| dataset | OHIO − E2E |", "|---|---|"]
            for row in table.rows:
                ohio, e2e = table.get(row, "OHIO BC"), table.get(row, "E2E BC")
                text = "–" if ohio is None or e2e is None else f"{ohio.mean - e2e.mean:.1f}"
                lines.append(f"| {row} | {text} |")
            return "\n".join(lines)

        return {"gap": gap}


def _build(context, row):
    with open(context.cache_dir / BUILDS_FILE, "a") as fh:
        fh.write(f"{row}\n")
    return {"offset": 0.0 if row == "easy" else -10.0}


DOMAIN = ToyDomain()


def race_shared(args):
    """``context.shared`` from another process: a slow build that counts its calls."""
    from ohio_opt.experiments import CellContext

    root, key = args
    cell = DOMAIN.cells("quick")[0]
    ctx = CellContext(cell, DOMAIN.preset("quick"), root=root)

    def build():
        with open(ctx.cache_dir / "count.txt", "a") as fh:
            fh.write("built\n")
        time.sleep(0.3)
        return {"value": 42}

    return ctx.shared(key, build)["value"]


# ------------------------------------------------------------------ evaluation on Ray


class DriftEnv:
    """A seeded scalar drift: ``x' = x + a + noise``, reward ``-x^2``, a random length.

    Reports a constraint violation when ``|a| > 1``, and in its infos the process's pid and
    a token naming the environment instance.
    With ``num_envs`` it runs that many episodes side by side (one generator per
    episode, all ending together after the first one's length).
    """

    def __init__(self, num_envs=None):
        if num_envs is not None:
            self.num_envs = num_envs
        self.width = num_envs or 1
        self.closed = False
        self.token = os.urandom(8).hex()

    def reset(self, seed=None, options=None):
        self.rngs = [np.random.default_rng(seed + k) for k in range(self.width)]
        self.x = np.array([r.normal() for r in self.rngs])
        self.left = 3 + int(self.rngs[0].integers(0, 5)) + int((options or {}).get("extra", 0))
        return self._obs(), {"pid": os.getpid(), "env": self.token}

    def _obs(self):
        return self.x.copy() if hasattr(self, "num_envs") else self.x[:1].copy()

    def step(self, action):
        a = np.asarray(action, dtype=float).reshape(self.width)
        self.x = self.x + a + np.array([0.1 * r.normal() for r in self.rngs])
        self.left -= 1
        done = np.full(self.width, self.left <= 0)
        reward = -self.x ** 2
        info = {"constraint_violations": np.abs(a) > 1.0, "x": self.x.copy(),
                "pid": os.getpid(), "env": self.token}
        if not hasattr(self, "num_envs"):
            return (self._obs(), float(reward[0]), bool(done[0]), False,
                    {**info, "constraint_violations": bool(info["constraint_violations"][0])})
        return self._obs(), reward, done, np.zeros(self.width, bool), info

    def close(self):
        self.closed = True


class NoisyAgent:
    """Pushes toward 0 with noise from its own generator, reseeded by ``reset(seed=)``."""

    name = "noisy"

    def reset(self, seed=None):
        self.rng = np.random.default_rng(1000 + seed)

    def act(self, obs):
        return -0.8 * np.asarray(obs) + self.rng.normal(0.0, 0.8, np.shape(obs))


class EnvReadingAgent:
    """Acts from the environment it holds (not from the observation it is given)."""

    def __init__(self, env):
        self.env = env

    def act(self, obs):
        return -0.5 * self.env.x[:1]
