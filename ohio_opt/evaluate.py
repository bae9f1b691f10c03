"""Evaluation of agents in gymnasium environments: returns, normalised scores, violations.

:func:`evaluate` runs an agent for a number of seeded episodes and reports the mean and
standard deviation of the undiscounted return, the normalised score
``100 · score / reference`` when a reference (oracle) return is given
(:func:`normalised_score`, the one score function of the package), and the number of
constraint violations where the environment reports them in ``info`` (by default under
``"constraint_violations"``; a bool counts as one). Environments that run several
episodes side by side (a ``num_envs`` attribute, observations and rewards with a leading
axis of that size, all episodes of one reset ending together) are run a batch at a time.
Policies that need more than the observation read ``info`` (``step(observation, info)``)
or hold the environment they act in. ``backend="ray"`` shards the episodes over Ray
tasks, each building its own environment, with the serial run's episodes as the result
(see :func:`evaluate`). :class:`LearningCurve` collects
evaluations over training and saves them as a PNG (matplotlib, Agg backend) and CSV.
Torch is not imported here.
"""

from __future__ import annotations

import csv
import inspect
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ohio_opt._validation import positive_int
from ohio_opt.errors import InputError

__all__ = ["EvaluationResult", "evaluate", "normalised_score", "LearningCurve", "VIOLATIONS_KEY"]

logger = logging.getLogger(__name__)

#: The ``info`` key read for constraint violations.
VIOLATIONS_KEY = "constraint_violations"
#: Safety cap on episode length when an environment never ends by itself.
DEFAULT_MAX_STEPS = 100_000


def normalised_score(returns: Any, reference: Any, *, random: Any = None) -> float:
    """``100 · (mean(returns) - mean(random)) / (mean(reference) - mean(random))``.

    With ``random=None`` (the paper's network domains and robotics tables) this is
    ``100 · mean(returns) / mean(reference)``, the reference being an oracle's or an
    expert's returns; with ``random`` the returns of a random policy it is D4RL's score.
    Each argument is a return or an array of returns; the means are taken over episodes.
    A reference whose mean equals ``random``'s (0 without it) is refused. Where returns
    are costs (negative), ``100 · mean / reference`` is still 100 at the reference but
    grows as the returns get worse: pass ``random=`` for a score that grows with the
    return.
    """
    def mean_of(x: Any, name: str) -> float:
        try:
            arr = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{name} must be a number or an array of returns, got "
                             f"{type(x).__name__}.") from None
        if arr.size == 0 or not np.all(np.isfinite(arr)):
            raise InputError(f"{name} must be a non-empty array of finite returns.")
        return float(arr.mean())

    base = 0.0 if random is None else mean_of(random, "random")
    span = mean_of(reference, "reference") - base
    if span == 0:
        raise InputError(
            "the reference's mean return must differ from "
            + ("the random policy's" if random is not None else "0")
            + " (the score divides by the difference); pass the oracle's or expert's "
            "returns as reference."
        )
    return 100.0 * (mean_of(returns, "returns") - base) / span


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate`.

    Attributes
    ----------
    returns
        Undiscounted return of each episode.
    lengths
        Steps of each episode.
    violations
        Constraint violations per episode, or None when the environment never reported any.
    reference
        The reference return used for the normalised score (None if not given).
    infos
        With ``keep_infos``: the last ``info`` of every episode.
    episode_infos
        With ``record_infos``: every episode's infos, the reset's first, then one per step.
    name
        What was evaluated (the agent's ``name`` where it has one).
    seconds
        Wall time of the episodes.
    """

    returns: np.ndarray
    lengths: np.ndarray
    violations: np.ndarray | None = None
    reference: float | None = None
    infos: list[dict[str, Any]] = field(default_factory=list, repr=False)
    episode_infos: list[list[dict[str, Any]]] = field(default_factory=list, repr=False)
    name: str = ""
    seconds: float = 0.0

    def info_totals(self, key: str, *, skip_reset: bool = True) -> np.ndarray:
        """``info[key]`` summed over each episode's recorded infos (``record_infos``),
        the reset's left out unless ``skip_reset=False``; one row per episode."""
        if not self.episode_infos:
            raise InputError("info_totals needs the infos of every step; evaluate with "
                             "record_infos=True")
        first = 1 if skip_reset else 0
        totals = []
        for infos in self.episode_infos:
            total: Any = 0.0
            for info in infos[first:]:
                if key in info:
                    total = total + np.asarray(info[key])
            totals.append(total)
        return np.asarray(totals)

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    @property
    def normalised_score(self) -> float | None:
        """:func:`normalised_score` of the returns against the reference (None without)."""
        if self.reference is None:
            return None
        return normalised_score(self.returns, self.reference)

    @property
    def normalised_std(self) -> float | None:
        """The episodes' standard deviation on the normalised scale (None without a
        reference)."""
        if self.reference is None:
            return None
        return 100.0 * self.std / abs(self.reference)

    @property
    def total_violations(self) -> int | None:
        return None if self.violations is None else int(self.violations.sum())

    def summary(self) -> str:
        """One line: ``mean ± std`` and, where known, the score and violations."""
        text = f"return {self.mean:.3f} ± {self.std:.3f} over {len(self.returns)} episodes"
        if self.reference is not None:
            text += f", score {self.normalised_score:.1f} ± {self.normalised_std:.1f}"
        if self.violations is not None:
            text += f", {self.total_violations} constraint violations"
        return text


def _count(value: Any) -> float:
    arr = np.asarray(value)
    if arr.dtype == bool:
        return float(arr.sum())
    return float(np.sum(arr))


def _step_fn(agent: Any) -> Callable[[np.ndarray, dict], np.ndarray]:
    if hasattr(agent, "step"):
        return lambda obs, info: agent.step(obs, info)
    if hasattr(agent, "act"):
        return lambda obs, info: agent.act(obs)
    if callable(agent):
        return lambda obs, info: agent(obs)
    raise InputError(
        f"agent {type(agent).__name__} has no step()/act() and is not callable; pass a "
        "HierarchicalAgent, an EndToEndAgent, a trained algorithm or a function obs -> action"
    )


def _reset_fn(agent: Any) -> Callable[[int], None]:
    reset = getattr(agent, "reset", None)
    if reset is None:
        return lambda seed: None
    try:
        takes_seed = "seed" in inspect.signature(reset).parameters
    except (TypeError, ValueError):
        takes_seed = False
    if takes_seed:
        return lambda seed: reset(seed=seed)
    return lambda seed: reset()


def _split_info(info: dict[str, Any], size: int, index: int) -> dict[str, Any]:
    """Episode ``index``'s entries of a batched ``info`` (arrays with a leading axis)."""
    return {k: (v[index] if np.ndim(v) and np.shape(v)[0] == size else v)
            for k, v in info.items()}


def evaluate(
    agent: Any,
    env_factory: Callable[[], Any],
    episodes: int,
    seed: int,
    *,
    reference: float | None = None,
    violations_key: str = VIOLATIONS_KEY,
    max_steps: int = DEFAULT_MAX_STEPS,
    keep_infos: bool = False,
    record_infos: bool = False,
    reset_options: dict[str, Any] | None = None,
    name: str | None = None,
    backend: str = "local",
    address: str | None = None,
) -> EvaluationResult:
    """Run ``agent`` for ``episodes`` episodes in environments made by ``env_factory``.

    Parameters
    ----------
    agent
        Anything with ``step(observation, info)``, ``act(observation)`` or a callable.
        ``reset()`` is called at the start of each episode when present
        (``reset(seed=...)`` with the episode's seed where it takes one).
    env_factory
        Returns a gymnasium environment; called once (once per Ray task with
        ``backend="ray"``). An environment with ``num_envs`` runs that many episodes side
        by side: ``reset(seed=seed + k)`` starts episodes ``k .. k + num_envs - 1`` (the
        environment derives one stream per episode), and the agent gets the batched
        observations.
    episodes
        Number of episodes (a multiple of ``num_envs`` for a batched environment).
    seed
        Episode ``i`` starts from ``env.reset(seed=seed + i)``.
    reference
        Reference return (oracle), nonzero, for the normalised score ``100 · mean / reference``.
    violations_key
        ``info`` key holding a step's constraint violations (count or bool; per episode
        in a batched environment).
    max_steps
        Episodes are cut after this many steps.
    keep_infos
        Keep the last ``info`` of every episode in the result.
    record_infos
        Keep every ``info`` of every episode, the reset's first
        (:attr:`EvaluationResult.episode_infos`, :meth:`EvaluationResult.info_totals`).
    reset_options
        Passed as ``env.reset(options=...)`` (e.g. given exogenous paths).
    name
        The result's name (default: the agent's ``name`` attribute, else its type).
    backend
        ``"local"``: every episode here, one after another. ``"ray"``: the episodes are
        cut into contiguous shards (whole ``num_envs`` batches, one shard per CPU of the
        Ray cluster) run as Ray tasks of one CPU each; every task unpickles the agent and
        ``env_factory`` and builds its own environment. Episode ``i`` still starts from
        ``reset(seed=seed + i)`` and the agent's ``reset(seed=seed + i)``, so the result
        is the serial one, episode for episode, wherever an episode depends only on its
        seed (what an agent carries from one episode into the next does not cross
        shards; each task runs on one thread, so arithmetic whose rounding depends on the
        thread count, such as large multi-threaded torch products, may differ in the last
        bits). The agent, ``env_factory`` and ``reset_options`` travel pickled
        together (cloudpickle, CasADi functions through CasADi's serialisation), so an
        agent holding the environment that ``env_factory`` returns gets that
        environment's copy on the worker; lambdas and closures travel by value, but an
        object holding an open resource (a running simulator, a file, a lock, a thread)
        does not pickle and is refused (InputError, naming which argument): build it
        inside ``env_factory`` instead. The infos kept travel back pickled too. Ray is
        started on this machine's cores unless it is running already, and shut down
        again if it was started here. Needs the ``ray`` extra.
    address
        With ``backend="ray"``: the Ray cluster to join.

    Returns
    -------
    EvaluationResult
    """
    positive_int(episodes, "episodes")
    if reference is not None:
        normalised_score(reference, reference)  # refuses a reference the score cannot use
    if backend not in ("local", "ray"):
        raise InputError(f"backend must be 'local' or 'ray', got {backend!r}.")
    if address is not None and backend != "ray":
        raise InputError("address joins a Ray cluster; pass backend='ray' with it.")
    options: dict[str, Any] = {"violations_key": violations_key, "max_steps": int(max_steps),
               "keep_infos": bool(keep_infos), "record_infos": bool(record_infos),
               "reset_options": reset_options}
    t0 = time.perf_counter()
    if backend == "ray":
        _step_fn(agent)  # refuses an agent that cannot act before anything is sent
        if not callable(env_factory):
            raise InputError(f"env_factory must be a callable returning an environment; got "
                             f"{type(env_factory).__name__}.")
        from ._sharding import evaluate_sharded

        parts = evaluate_sharded(_run_episodes, _env_width, agent, env_factory, int(episodes),
                                 int(seed), options, address=address)
    else:
        parts = [_run_episodes(agent, env_factory, 0, int(episodes), int(seed), **options)]
    reported = any(p["reported"] for p in parts)
    result = EvaluationResult(
        returns=np.concatenate([p["returns"] for p in parts]),
        lengths=np.concatenate([p["lengths"] for p in parts]),
        violations=(np.concatenate([p["violations"] for p in parts]).astype(int)
                    if reported else None),
        reference=reference,
        infos=[i for p in parts for i in p["infos"]],
        episode_infos=[i for p in parts for i in p["recorded"]],
        name=name if name is not None else str(getattr(agent, "name", type(agent).__name__)),
        seconds=time.perf_counter() - t0,
    )
    logger.info("evaluate: %s", result.summary())
    return result


def _env_width(env_factory: Callable[[], Any]) -> int | None:
    """``num_envs`` of the environment ``env_factory`` makes (None when it has none)."""
    env = env_factory()
    try:
        width = getattr(env, "num_envs", None)
    finally:
        close = getattr(env, "close", None)
        if close is not None:
            close()
    return None if width is None else int(width)


def _run_episodes(agent: Any, env_factory: Callable[[], Any], first_episode: int,
                 episodes: int, seed: int, *, violations_key: str, max_steps: int,
                 keep_infos: bool, record_infos: bool,
                 reset_options: dict[str, Any] | None) -> dict[str, Any]:
    """Episodes ``first_episode .. first_episode + episodes - 1`` of :func:`evaluate`.

    Builds the environment, runs the episodes (episode ``i`` from ``reset(seed=seed +
    i)``) and returns their ``returns``, ``lengths``, ``violations``, ``reported`` (whether
    any step reported violations), ``infos`` and ``recorded``; both backends run this.
    """
    env = env_factory()
    try:
        step = _step_fn(agent)
        reset_agent = _reset_fn(agent)
        width = getattr(env, "num_envs", None)
        batch = 1 if width is None else int(width)
        if batch < 1 or episodes % batch or first_episode % batch:
            raise InputError(f"episodes ({episodes}) must be a multiple of the environment's "
                             f"num_envs ({width})")
        returns = np.zeros(episodes)
        lengths = np.zeros(episodes, dtype=int)
        violations = np.zeros(episodes)
        reported = False
        infos: list[dict[str, Any]] = []
        recorded: list[list[dict[str, Any]]] = []
        for first in range(0, episodes, batch):
            rows = slice(first, first + batch)
            episode_seed = seed + first_episode + first
            reset_agent(episode_seed)
            obs, info = env.reset(seed=episode_seed, options=reset_options)
            steps: list[dict[str, Any]] = [info] if record_infos else []
            done = np.zeros(batch, dtype=bool)
            total = np.zeros(batch) if width is not None else 0.0
            count = np.zeros(batch)
            t = 0
            while not done.all() and t < max_steps:
                obs, reward, terminated, truncated, info = env.step(step(obs, info))
                if width is None:
                    total += float(reward)
                else:
                    total += np.asarray(reward, dtype=np.float64)
                t += 1
                lengths[rows] += ~done
                done = done | np.asarray(terminated | truncated, dtype=bool).reshape(batch)
                if violations_key in info:
                    reported = True
                    if width is None:
                        count += _count(info[violations_key])
                    else:
                        count += np.asarray(info[violations_key], dtype=np.float64)
                if record_infos:
                    steps.append(info)
            returns[rows], violations[rows] = total, count
            if width is None:
                if keep_infos:
                    infos.append(dict(info))
                if record_infos:
                    recorded.append(steps)
            else:
                for k in range(batch):
                    if keep_infos:
                        infos.append(_split_info(info, batch, k))
                    if record_infos:
                        recorded.append([_split_info(i, batch, k) for i in steps])
    finally:
        close = getattr(env, "close", None)
        if close is not None:
            close()
    return {"returns": returns, "lengths": lengths, "violations": violations,
            "reported": reported, "infos": infos, "recorded": recorded}


class LearningCurve:
    """Evaluation results over training, saved as a PNG and a CSV.

    Examples
    --------
    >>> curve = LearningCurve("IQL")                                  # doctest: +SKIP
    >>> curve.add(step, evaluate(agent, make_env, 10, seed=0))         # doctest: +SKIP
    >>> curve.plot("curve.png")                                        # doctest: +SKIP
    """

    def __init__(self, label: str = "agent") -> None:
        self.label = label
        self.steps: list[int] = []
        self.results: list[EvaluationResult] = []

    def add(self, step: int, result: EvaluationResult) -> None:
        """Record the evaluation made after ``step`` training updates."""
        self.steps.append(int(step))
        self.results.append(result)

    def _values(self) -> tuple[np.ndarray, np.ndarray, str]:
        normalised = all(r.reference is not None for r in self.results)
        if normalised:
            mean = np.array([r.normalised_score for r in self.results], dtype=float)
            std = np.array([r.normalised_std for r in self.results], dtype=float)
            return mean, std, "normalised score"
        mean = np.array([r.mean for r in self.results])
        std = np.array([r.std for r in self.results])
        return mean, std, "return"

    def plot(self, path: str | os.PathLike[str], title: str | None = None) -> Path:
        """Save mean ± std against training steps as a PNG; returns the path."""
        if not self.results:
            raise InputError("the learning curve is empty; add() evaluations first")
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        mean, std, ylabel = self._values()
        steps = np.asarray(self.steps)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(steps, mean, marker="o", label=self.label)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
        ax.set_xlabel("gradient updates")
        ax.set_ylabel(ylabel)
        ax.set_title(title or f"{self.label}: {ylabel} (mean ± std)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=100)
        plt.close(fig)
        return out

    def to_csv(self, path: str | os.PathLike[str]) -> Path:
        """Write ``step, mean, std, score, violations`` rows."""
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(out, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(["step", "mean", "std", "normalised_score", "violations"])
            for s, r in zip(self.steps, self.results, strict=True):
                writer.writerow([s, r.mean, r.std, r.normalised_score, r.total_violations])
        return out
