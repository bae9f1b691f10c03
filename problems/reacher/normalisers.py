"""Table 1's normaliser: the online SAC agent's deterministic evaluation return.

The paper scores a policy as ``100 × return / online RL performance``: the return of the
online SAC agent whose replay data became the dataset, evaluated deterministically (the
actor's mean action) on 30 episodes. Here that agent is the row's SAC expert
(``train_experts``: hierarchical for HR, flat for the E2E rows) and its 30 episodes are the
evaluation resets of the cell it normalises (the seed stream
``experiment.EVAL_SEED_OFFSET + seed``), so policy and agent meet the same targets and
arm starts. The hierarchical agent runs under the original LQR (the one it was trained
with), whatever the row's controller.

``NORMALISERS`` (defined in ``experiment`` with ``KIND_OF_SOURCE`` and ``evaluate_agent``,
which the cells use) names the two normalisers a Table 1 record carries in
``metrics["normalisers"]``: ``"agent"`` (the default, the paper's) and ``"dataset"`` (the
mean return of the row's dataset, stochastic actions: the normaliser of the project's
first Table 1). The record's ``reference`` is the agent's.

``python -m ohio_opt.problems.reacher.normalisers`` evaluates the shipped experts
(``results/reacher/experts``) on the evaluation resets of seeds 0, 1, 2 and writes
:data:`AGENT_RETURNS` with every return and its provenance (command, commit, the expert
files' SHA-256, package versions, wall time); ``--apply results`` then sets the
``reference`` of the stored ``paper`` records that were made with the dataset normaliser
from that file (their old reference kept as ``metrics["normalisers"]["dataset"]``, the
change noted in ``renormalised``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt.errors import DatasetError, InputError

from .collect import episode_seeds
from .experiment import (
    EVAL_SEED_OFFSET,
    KIND_OF_SOURCE,
    NORMALISERS,
    evaluate_agent,
    find_expert,
    source_of_row,
)

log = logging.getLogger(__name__)

__all__ = [
    "NORMALISERS",
    "AGENT_EPISODES",
    "AGENT_RETURNS",
    "KIND_OF_SOURCE",
    "agent_returns",
    "evaluate_agent",
    "write_agent_returns",
    "read_agent_returns",
    "agent_reference",
    "apply_agent_references",
]

#: Episodes of the agent's evaluation (the paper's 30).
AGENT_EPISODES = 30
#: Where the shipped experts' evaluation returns are kept (relative to a checkout).
AGENT_RETURNS = Path("results") / "reacher" / "agent_returns.json"
_FORMAT = "ohio-opt/reacher-agent-returns/1"


def agent_returns(expert_path: str | Path, kind: str, stream: int,
                  episodes: int = AGENT_EPISODES) -> dict[str, Any]:
    """The deterministic evaluation of the expert at ``expert_path`` on ``episodes``
    episodes of the seed stream ``stream``: ``{"stream", "seeds", "returns", "mean", "std"}``."""
    from .train_experts import load_expert

    seeds = episode_seeds(episodes, stream)
    returns = evaluate_agent(load_expert(Path(expert_path)), kind, seeds)
    return {"stream": int(stream), "seeds": [int(s) for s in seeds],
            "returns": [float(r) for r in returns], "mean": float(np.mean(returns)),
            "std": float(np.std(returns))}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_agent_returns(expert_dir: str | Path, seeds: Sequence[int] = (0, 1, 2),
                        out: str | Path = AGENT_RETURNS, command: str | None = None,
                        episodes: int = AGENT_EPISODES) -> dict[str, Any]:
    """Evaluate both experts of ``expert_dir`` on the evaluation resets of ``seeds`` and
    write the returns with their provenance to ``out``; returns what was written."""
    from ohio_opt.experiments.provenance import tree_state
    from ohio_opt.experiments.store import run_info

    state = tree_state(__name__)
    t0 = time.perf_counter()
    experts: dict[str, Any] = {}
    for source, kind in KIND_OF_SOURCE.items():
        path, meta = find_expert(expert_dir, kind)
        if not meta["finished"]:
            raise InputError(f"the {kind} expert in {expert_dir} has not finished training "
                             f"({meta['path']}); the normaliser is the finished agent's.")
        experts[kind] = {"dataset": source, "path": str(path), "sha256": _sha256(path),
                         "env_steps": meta["env_steps"], "updates": meta["updates"],
                         "evaluations": {str(s): agent_returns(path, kind, EVAL_SEED_OFFSET + s,
                                                               episodes) for s in seeds}}
    info = run_info(command=command)
    data = {"format": _FORMAT, "episodes": int(episodes), "deterministic": True,
            "eval_seed_offset": EVAL_SEED_OFFSET, "experts": experts,
            "wall_seconds": time.perf_counter() - t0,
            "finished": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "command": info.get("command"), "versions": info.get("versions"),
            "machine": info.get("machine"), "provenance": state.to_dict()}
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n")
    return data


def read_agent_returns(path: str | Path = AGENT_RETURNS) -> dict[str, Any]:
    """The file :func:`write_agent_returns` wrote."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"no agent returns at {p}; write them with `python -m "
                         "ohio_opt.problems.reacher.normalisers`.")
    data = json.loads(p.read_text())
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        raise DatasetError(f"{p} is not a reacher agent-returns file ({_FORMAT}).")
    return data


def agent_reference(data: dict[str, Any], source: str, seed: int) -> float:
    """The agent's mean return behind dataset ``source`` (``"HR"``/``"E2E"``) on the
    evaluation resets of BC seed ``seed``."""
    if source not in KIND_OF_SOURCE:
        raise InputError(f"the datasets are {sorted(KIND_OF_SOURCE)}; got {source!r}.")
    evals = data["experts"][KIND_OF_SOURCE[source]]["evaluations"]
    if str(seed) not in evals:
        raise InputError(f"the agent returns hold seeds {sorted(evals)}, not {seed}.")
    return float(evals[str(seed)]["mean"])


def apply_agent_references(store_root: str | Path, path: str | Path = AGENT_RETURNS,
                           preset: str = "paper", command: str | None = None) -> list[Path]:
    """Set the agent's return as the ``reference`` of the stored SAC-expert records of
    ``preset`` that still hold the dataset's (records without ``metrics["normalisers"]``).

    Each such record keeps its old reference as ``metrics["normalisers"]["dataset"]``
    beside the agent's, and says in ``renormalised`` what changed, from which file (its
    commit and command) and by which command. Scores are not touched. Returns the files
    rewritten.
    """
    from ohio_opt.experiments import Store

    data = read_agent_returns(path)
    store = Store(store_root)
    changed = []
    for rec in store.records("reacher", preset):
        if "normalisers" in rec.outcome.metrics or rec.outcome.budget.get("experts") != "sac":
            continue
        source = source_of_row(rec.cell.dataset)
        kind = KIND_OF_SOURCE[source]
        old = rec.outcome.reference
        new = agent_reference(data, source, rec.cell.seed)
        rec.outcome.metrics["normalisers"] = {"agent": new, "dataset": old}
        rec.outcome.reference = new
        rec.info["renormalised"] = {
            "reference": "agent", "was": "dataset", "from": str(path),
            "agent_sha256": data["experts"][kind]["sha256"],
            "agent_returns_commit": data["provenance"].get("commit"),
            "agent_returns_command": data.get("command"), "command": command}
        changed.append(store.write(rec))
    return changed


def main(argv: list[str] | None = None) -> None:
    import sys

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--expert-dir", default=str(Path("results") / "reacher" / "experts"))
    parser.add_argument("--out", default=str(AGENT_RETURNS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--apply", metavar="STORE", default=None,
                        help="instead of evaluating: set the agent references in the store "
                        "STORE (e.g. results) from --out")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    command = "python -m ohio_opt.problems.reacher.normalisers " + " ".join(
        sys.argv[1:] if argv is None else argv)
    if args.apply:
        for p in apply_agent_references(args.apply, args.out, command=command.strip()):
            log.info("%s", p)
        return
    data = write_agent_returns(args.expert_dir, args.seeds, args.out, command=command.strip())
    for kind, e in data["experts"].items():
        means = ", ".join(f"seed {s}: {v['mean']:.1f}" for s, v in e["evaluations"].items())
        log.info("%s: %s", kind, means)


if __name__ == "__main__":
    main()
