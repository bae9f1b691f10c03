"""Soft actor-critic (Haarnoja et al. 2018) for online training and fine-tuning.

Twin critics (one batched ensemble) with polyak targets, a tanh-Gaussian policy and an
entropy temperature that is fixed (0.3, the OHIO paper's default) or tuned toward a target
entropy. ``train_online`` runs episodes in a gymnasium environment; given an offline
dataset it follows the paper's fine-tuning schedule: only the critics learn during the
first ``critic_only_episodes`` episodes, and the offline share of each batch decays
linearly from ``offline_ratio_start`` to ``offline_ratio_end`` over
``offline_decay_episodes`` episodes.

``train_online`` also takes a vectorised environment (a gymnasium ``VectorEnv`` such as
``gymnasium.vector.SyncVectorEnv``): the policy acts for all sub-environments in one
forward pass, their transitions enter the replay at once, and each vector step is
followed by ``updates_per_step`` updates per transition collected, so the
update-to-data ratio is the single environment's.

As in the other algorithms, critic, actor and temperature losses are summed into one
backward pass: the actor's Q-values use the critic with detached parameters, and the
critic's target uses no gradient, so each loss reaches only its own parameters.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ohio_opt.errors import InputError
from ohio_opt.rl.base import OfflineAlgorithm, TDConfig, check_validation
from ohio_opt.rl.utils import TransitionBuffer

__all__ = [
    "SACConfig",
    "SAC",
    "FineTuneSchedule",
    "soft_td_targets",
    "sac_actor_loss",
    "temperature_loss",
    "Temperature",
]

logger = logging.getLogger(__name__)

#: Buffers that describe the graph rather than learnt weights; kept by ``initialize_from``.
GRAPH_BUFFERS = frozenset({"adjacency", "src", "dst", "edge_attr", "origins", "destinations"})


@dataclasses.dataclass(frozen=True)
class FineTuneSchedule:
    """How an offline policy is fine-tuned online (the OHIO paper's schedule)."""

    # Episodes at the start during which only the critics are updated.
    critic_only_episodes: int = 200
    # Share of each batch drawn from the offline dataset in the first episode.
    offline_ratio_start: float = 0.5
    # Share after ``offline_decay_episodes`` episodes.
    offline_ratio_end: float = 0.0
    # Episodes over which the share decays linearly.
    offline_decay_episodes: int = 3000

    def __post_init__(self) -> None:
        for name in ("offline_ratio_start", "offline_ratio_end"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputError(f"{name} must lie in [0, 1]; got {value}")
        if self.critic_only_episodes < 0 or self.offline_decay_episodes < 0:
            raise InputError("critic_only_episodes and offline_decay_episodes must be >= 0")

    def offline_ratio(self, episode: int) -> float:
        """Offline share of the batch in ``episode`` (0-based)."""
        if self.offline_decay_episodes == 0:
            return self.offline_ratio_end
        frac = min(1.0, episode / self.offline_decay_episodes)
        return self.offline_ratio_start + frac * (self.offline_ratio_end - self.offline_ratio_start)

    def update_actor(self, episode: int) -> bool:
        """Whether the actor learns in ``episode``."""
        return episode >= self.critic_only_episodes


@dataclasses.dataclass(frozen=True)
class SACConfig(TDConfig):
    """SAC settings.

    Online, the defaults keep the paper's update-to-data ratio whatever the number of
    environments: one update of ``batch_size`` transitions per transition collected
    (``updates_per_step=1``, ``online_batch_size=None``), so N vectorised envs give N
    updates per vector step. The larger-batch option (``online_batch_size`` above
    ``batch_size`` with ``updates_per_step`` below 1) does fewer updates on bigger
    batches; it samples fewer transitions per env step, which is where its speed comes
    from (at width 256 an update on a CPU costs about in proportion to its batch), and it
    changes learning.
    """

    # Learning rate of the policy.
    actor_learning_rate: float = 3e-4
    # Learning rate of the critics.
    critic_learning_rate: float = 3e-4
    # Learning rate of the log-temperature when it is tuned.
    temperature_learning_rate: float = 3e-4
    # Entropy temperature (fixed unless autotune_temperature).
    temperature: float = 0.3
    # Tune the temperature toward target_entropy instead of keeping it fixed.
    autotune_temperature: bool = False
    # Target entropy when tuning; None means -prod(action_shape).
    target_entropy: float | None = None
    # Policy head.
    head: str = "tanh_gaussian"
    # Online: gradient updates per environment transition. With a vectorised env of N
    # sub-environments one vector step gives N transitions and so updates_per_step * N
    # updates (fractions carry over: 0.25 with 8 envs gives 2 per vector step). The
    # default 1 is the paper's update-to-data ratio.
    updates_per_step: float = 1
    # Online: transitions per online update; None uses batch_size (the paper's). The
    # larger-batch option pairs a larger online_batch_size with a smaller
    # updates_per_step (e.g. 200 and 0.25: a quarter of the updates, each on twice the
    # batch, so half the sampled transitions per env step); it changes learning, unlike
    # the number of environments.
    online_batch_size: int | None = None
    # Online: environment steps with uniform random actions before learning (from scratch).
    warmup_steps: int = 1000
    # Online: the warm-up's actions: "uniform" over the env's action bounds, or "policy"
    # (the untrained policy sampled, as some research code does; the only choice for an
    # action space without finite bounds, e.g. a softplus-Gaussian over counts).
    warmup_actions: str = "uniform"
    # Online: the action each transition keeps in the replay: "policy" (the one the policy
    # gave the env) or "env" (the env's info["replay_action"], e.g. the action as the env
    # applied it after rounding, as some research code stores it).
    replay_actions: str = "policy"
    # Online: replay buffer capacity (transitions).
    replay_capacity: int = 1_000_000
    # Fine-tuning schedule used when train_online gets an offline dataset.
    schedule: FineTuneSchedule = dataclasses.field(default_factory=FineTuneSchedule)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.temperature <= 0:
            raise InputError(f"temperature must be positive; got {self.temperature}")
        if self.head == "deterministic":
            raise InputError("SAC needs a stochastic head; use 'tanh_gaussian'")
        if isinstance(self.schedule, dict):
            object.__setattr__(self, "schedule", FineTuneSchedule(**self.schedule))
        if not (isinstance(self.updates_per_step, int | float) and self.updates_per_step > 0):
            raise InputError(
                f"updates_per_step must be a positive number; got {self.updates_per_step!r}"
            )
        if self.warmup_actions not in ("uniform", "policy"):
            raise InputError(f"warmup_actions must be 'uniform' or 'policy'; got "
                             f"{self.warmup_actions!r}")
        if self.replay_actions not in ("policy", "env"):
            raise InputError(f"replay_actions must be 'policy' or 'env'; got "
                             f"{self.replay_actions!r}")
        if self.online_batch_size is not None and self.online_batch_size < 1:
            raise InputError(
                "online_batch_size must be a positive integer or None (batch_size); got "
                f"{self.online_batch_size!r}"
            )


class Temperature(torch.nn.Module):
    """Holds ``log α`` (entropy temperature) as a parameter."""

    def __init__(self, initial: float) -> None:
        super().__init__()
        self.log_value = torch.nn.Parameter(torch.tensor(math.log(initial)))

    def forward(self) -> torch.Tensor:
        return self.log_value.exp()


def soft_td_targets(
    rewards: torch.Tensor,
    terminals: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor | None,
    temperature: torch.Tensor | float,
    discount: float,
) -> torch.Tensor:
    """``r + γ (1 - d) (min Q'(s', a') - α log π(a'|s'))`` (no entropy term if log_prob None)."""
    value = next_q if next_log_prob is None else next_q - temperature * next_log_prob
    return rewards + discount * (1.0 - terminals) * value


def sac_actor_loss(
    q_new: torch.Tensor, log_prob: torch.Tensor, temperature: torch.Tensor | float
) -> torch.Tensor:
    """``mean(α log π(a|s) - min Q(s, a))`` with ``a ~ π`` reparameterised."""
    return (temperature * log_prob - q_new).mean()


def temperature_loss(
    log_temperature: torch.Tensor, log_prob: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """``-mean(log α · (log π + H_target))``, minimised when entropy equals the target."""
    return -(log_temperature * (log_prob.detach() + target_entropy)).mean()


class _Replay:
    """A ring buffer of raw transitions for online training."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], act_shape: tuple[int, ...]):
        self.capacity = capacity
        self.obs = np.zeros((capacity, *obs_shape), np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), np.float32)
        self.actions = np.zeros((capacity, *act_shape), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminals = np.zeros(capacity, np.float32)
        self.size = 0
        self.pos = 0

    def add(self, obs, action, reward, next_obs, terminal) -> None:
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_obs[i], self.terminals[i] = next_obs, float(terminal)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def add_batch(self, obs, actions, rewards, next_obs, terminals) -> None:
        """Add ``len(obs)`` transitions at once (oldest overwritten past capacity)."""
        n = len(obs)
        if n == 0:
            return
        if n > self.capacity:  # only the newest ``capacity`` survive, as with add()
            cut = n - self.capacity
            self.pos = (self.pos + cut) % self.capacity
            obs, actions, rewards = obs[cut:], actions[cut:], rewards[cut:]
            next_obs, terminals = next_obs[cut:], terminals[cut:]
            n = self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx], self.actions[idx] = obs, actions
        self.rewards[idx] = np.asarray(rewards, np.float32).reshape(-1)
        self.next_obs[idx] = next_obs
        self.terminals[idx] = np.asarray(terminals, np.float32).reshape(-1)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, rng: np.random.Generator,
               device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """``n`` transitions drawn uniformly, as tensors on ``device`` (the learner's)."""
        idx = rng.integers(0, self.size, n)
        arrays = {
            "observations": self.obs[idx],
            "actions": self.actions[idx],
            "rewards": self.rewards[idx],
            "next_observations": self.next_obs[idx],
            "terminals": self.terminals[idx],
        }
        return {k: torch.from_numpy(v).to(device) for k, v in arrays.items()}


class SAC(OfflineAlgorithm):
    """Soft actor-critic; see :class:`SACConfig`."""

    config_class = SACConfig
    config: SACConfig
    trains_online = True
    module_names = ("actor", "critic", "critic_target", "temperature")

    def _build(self) -> None:
        cfg = self.config
        self.build_actor_critic(cfg.head)
        self.temperature = Temperature(cfg.temperature)
        self.target_entropy = (
            float(-np.prod(self.action_shape)) if cfg.target_entropy is None
            else cfg.target_entropy
        )
        self.actor_critic_optimizer(self.actor, self.critic, self.critic_target, [
            (self.temperature, cfg.autotune_temperature, cfg.temperature_learning_rate),
        ])
        self._update_actor = True
        self._rng = np.random.default_rng(cfg.seed)

    def _losses(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cfg = self.config
        obs, actions = batch["observations"], batch["actions"]
        alpha = self.temperature().detach()
        with torch.no_grad():
            next_a, next_logp = self.actor.sample(batch["next_observations"])
            next_q = self.critic_target(batch["next_observations"], next_a).min(0).values
            targets = soft_td_targets(
                batch["rewards"], batch["terminals"], next_q, next_logp, alpha, cfg.discount
            )
        q = self.critic(obs, actions)
        critic_loss = (q - targets).pow(2).mean(1).sum()
        loss = critic_loss
        metrics = {
            "critic/q_loss": critic_loss.detach(),
            "critic/q_mean": q.detach().mean(),
            "actor/temperature": alpha,
        }
        if self._update_actor:
            new_a, logp = self.actor.sample(obs)
            q_new = self.critic(obs, new_a, detach_params=True).min(0).values
            actor_loss = sac_actor_loss(q_new, logp, alpha)
            loss = loss + actor_loss
            metrics["actor/loss"] = actor_loss.detach()
            metrics["actor/entropy"] = -logp.detach().mean()
            if cfg.autotune_temperature:
                loss = loss + temperature_loss(
                    self.temperature.log_value, logp, self.target_entropy
                )
        return loss, metrics

    def initialize_from(self, other: OfflineAlgorithm) -> None:
        """Copy the actor, critics and observation statistics of an offline algorithm.

        The other algorithm must have an actor with the same head and architecture (CQL's
        tanh-Gaussian actor, or IQL built with ``head="tanh_gaussian"``) and, to copy
        critics, twin critics of the same shape. The graph itself (adjacency, edge lists,
        edge features: :data:`GRAPH_BUFFERS`) stays this algorithm's: graph encoders share
        their weights over nodes, so a policy trained on one network can be fine-tuned on
        another with the same feature widths. Observation statistics move with it when
        both use ``observation_statistics="feature"`` (one pair per feature, whatever the
        number of nodes); per-entry statistics move only between equal shapes.
        """
        pairs = [("actor", other.actor)] + [
            (name, getattr(other, name)) for name in ("critic", "critic_target")
            if getattr(other, name, None) is not None
        ]
        for name, source in pairs:
            target = getattr(self, name)
            state = {k: v for k, v in source.state_dict().items()
                     if k.rsplit(".", 1)[-1] not in GRAPH_BUFFERS}
            try:
                result = target.load_state_dict(state, strict=False)
            except RuntimeError as exc:
                raise InputError(
                    f"cannot initialise SAC's {name} from {type(other).__name__}: shapes "
                    f"differ (build both with the same network config and head). {exc}"
                ) from exc
            missing = [k for k in result.missing_keys
                       if k.rsplit(".", 1)[-1] not in GRAPH_BUFFERS]
            if missing or result.unexpected_keys:
                raise InputError(
                    f"cannot initialise SAC's {name} from {type(other).__name__}: the "
                    f"networks differ (missing {missing[:3]}, unexpected "
                    f"{result.unexpected_keys[:3]}); build both with the same network "
                    "config and head."
                )
        mine, theirs = self.normalizer, other.normalizer
        if mine.statistics == theirs.statistics and mine.mean.shape == theirs.mean.shape:
            mine.load_state_dict(theirs.state_dict())
        elif theirs.enabled:
            raise InputError(
                f"cannot copy {theirs.statistics}-wise observation statistics of shape "
                f"{tuple(theirs.mean.shape)} to {mine.statistics}-wise ones of shape "
                f"{tuple(mine.mean.shape)}; for policies that move between graphs build "
                "both with observation_statistics='feature'"
            )
        self.total_updates = max(self.total_updates, 1)  # keep fitted statistics on fit()

    def train_online(
        self,
        env: Any,
        episodes: int,
        offline_dataset: Any = None,
        seed: int | None = None,
        progress: bool = True,
        callback: Callable[[int, float], object] | None = None,
        validate: Callable[[Any], float] | None = None,
        validate_every: int | None = None,
    ) -> list[float]:
        """Train in a gymnasium environment for ``episodes`` episodes.

        Parameters
        ----------
        env
            A gymnasium environment with observations of ``observation_shape`` and actions
            of ``action_shape``, or a vectorised one (a gymnasium ``VectorEnv``, e.g.
            ``gymnasium.vector.SyncVectorEnv``, or any env with ``num_envs`` and the batched
            ``reset`` / ``step``). A vectorised env runs its ``num_envs`` sub-environments
            in rounds: all reset together, the policy acts for all in one forward pass,
            their transitions enter the replay at once, and each vector step is followed
            by ``updates_per_step`` updates per transition (the single environment's
            update-to-data ratio). A round ends when every sub-environment has finished
            one episode; a sub-environment that finishes earlier is stepped on with its
            transitions discarded, which needs gymnasium's ``NEXT_STEP`` or ``SAME_STEP``
            autoreset (an env without ``metadata["autoreset_mode"]`` is taken as
            ``NEXT_STEP``: its observation on the finishing step is the final one).
        episodes
            Episodes to run; with a vectorised env a multiple of ``num_envs``.
        offline_dataset
            When given, fine-tune with ``config.schedule``: batches mix offline and online
            transitions and the actor waits ``critic_only_episodes`` episodes. With a
            vectorised env the schedule's episode is the round's first (the episodes
            finished before it), for all its sub-environments.
        seed
            Seed of the first ``env.reset`` (later resets continue its stream; a
            gymnasium vector env seeds sub-environment ``i`` with ``seed + i``).
        callback
            Called as ``callback(episode, episode_return)`` after every episode (0-based),
            e.g. to evaluate the deterministic policy during training; its result is
            ignored. With a vectorised env it is called after each round for the round's
            episodes in sub-environment order (round ``r``'s are ``r * num_envs + i``).
        validate, validate_every
            ``validate(self) -> float`` scores the policy (e.g. the mean return of a few
            validation episodes in another environment, never the evaluation ones); it is
            called before the first episode, whenever the episodes done reach a multiple
            of ``validate_every`` (with a vectorised env, checked after each round) and
            after the last, and :attr:`validation_curve` is restarted with one
            ``[episodes done, score]`` per call (after the callbacks of that episode).

        Returns
        -------
        list of float
            The undiscounted return of each episode (a round's in sub-environment order).
        """
        cfg = self.config
        sched = cfg.schedule
        check_validation(validate, validate_every, "episodes")
        num_envs = getattr(env, "num_envs", None)
        vector = isinstance(num_envs, int)
        n_envs = num_envs if isinstance(num_envs, int) else 1
        if vector and (n_envs < 1 or episodes % n_envs):
            raise InputError(
                f"episodes ({episodes}) must be a multiple of the vectorised env's num_envs "
                f"({n_envs}): every round runs one episode in each sub-environment"
            )
        meta = getattr(env, "metadata", None)
        mode = meta.get("autoreset_mode", "NextStep") if isinstance(meta, dict) else "NextStep"
        mode = str(getattr(mode, "value", mode))  # gymnasium's AutoresetMode or its value
        same_step, disabled = vector and mode == "SameStep", vector and mode == "Disabled"
        space = getattr(env, "single_action_space" if vector else "action_space", None)
        low = getattr(space, "low", -np.ones(self.action_shape))
        high = getattr(space, "high", np.ones(self.action_shape))
        uniform_warmup = offline_dataset is None and cfg.warmup_actions == "uniform"
        if uniform_warmup and cfg.warmup_steps > 0 and not (
                np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise InputError(
                "the env's action space has no finite bounds to draw uniform warm-up "
                "actions from; build SAC with warmup_actions='policy'")
        replay = _Replay(cfg.replay_capacity, self.observation_shape, self.action_shape)
        offline: TransitionBuffer | None = None
        if offline_dataset is not None:
            offline = self.make_buffer(offline_dataset)
        batch = cfg.online_batch_size or cfg.batch_size
        returns: list[float] = []
        env_steps = 0
        credit = 0.0  # updates owed (fractional updates_per_step carries over)
        rounds = episodes // n_envs
        bar = tqdm(range(rounds), disable=not progress, desc="SAC online", leave=False)
        if validate is not None:
            self.validation_curve = []
            self.record_validation(0, validate)
        for r in bar:
            episode = r * n_envs
            obs, _ = env.reset(seed=(seed if seed is not None else cfg.seed) if r == 0
                               else None)
            obs = np.asarray(obs) if vector else np.asarray(obs)[None]
            ratio = sched.offline_ratio(episode) if offline is not None else 0.0
            self._update_actor = offline is None or sched.update_actor(episode)
            active = np.ones(n_envs, dtype=bool)
            totals = np.zeros(n_envs)
            while active.any():
                if uniform_warmup and env_steps < cfg.warmup_steps:
                    action = self._rng.uniform(
                        low, high, (n_envs, *self.action_shape)).astype(np.float32)
                else:
                    action = self.act(obs, deterministic=False)
                if vector:
                    next_obs, reward, terminated, truncated, info = env.step(action)
                    next_obs = np.asarray(next_obs)
                else:
                    one = env.step(action[0])
                    next_obs, info = np.asarray(one[0])[None], one[4]
                    reward, terminated, truncated = (np.array([x]) for x in one[1:4])
                reward = np.asarray(reward, dtype=np.float64).reshape(n_envs)
                terminated = np.asarray(terminated, dtype=bool).reshape(n_envs)
                done = terminated | np.asarray(truncated, dtype=bool).reshape(n_envs)
                final = next_obs
                if same_step and (done & active).any():
                    final = next_obs.copy()
                    for j in np.flatnonzero(done & active):
                        final[j] = info["final_obs"][j]
                new = int(np.count_nonzero(active))
                kept = action
                if cfg.replay_actions == "env":
                    kept = self._reported_actions(info, active, vector, action)
                if new == n_envs:
                    replay.add_batch(obs, kept, reward, final, terminated)
                else:
                    replay.add_batch(obs[active], kept[active], reward[active],
                                     final[active], terminated[active])
                totals[active] += reward[active]
                env_steps += new
                active &= ~done
                if disabled and active.any() and done.any():
                    raise InputError(
                        "sub-environments finished their episodes at different steps "
                        "under autoreset_mode DISABLED; build the vector env with "
                        "autoreset_mode=NEXT_STEP (gymnasium's default) or SAME_STEP"
                    )
                obs = next_obs
                learn = replay.size >= batch and (
                    offline is not None or env_steps >= cfg.warmup_steps
                )
                if learn:
                    credit += cfg.updates_per_step * new
                    count = math.floor(credit + 1e-9)
                    credit -= count
                    for _ in range(count):
                        self._online_update(replay, offline, ratio, batch)
            for i in range(n_envs):
                returns.append(float(totals[i]))
                if callback is not None:
                    callback(episode + i, float(totals[i]))
            finished = episode + n_envs
            if validate is not None and (finished // int(validate_every or 1)
                                         > episode // int(validate_every or 1)
                                         or finished == episodes):
                self.record_validation(finished, validate)
            bar.set_postfix(ret=f"{float(totals.mean()):.3g}")
        self._update_actor = True
        return returns

    def _reported_actions(self, info: Any, active: np.ndarray, vector: bool,
                          action: np.ndarray) -> np.ndarray:
        """The env's ``info["replay_action"]`` for each active sub-environment, as
        ``(n_envs, *action_shape)`` (``replay_actions="env"``); the policy's action where a
        sub-environment is inactive (its transition is not kept)."""
        reported = info.get("replay_action") if isinstance(info, dict) else None
        if reported is None:
            raise InputError("replay_actions='env' keeps the env's info['replay_action'], "
                             "which this env does not report; report it in step()'s info "
                             "or build SAC with replay_actions='policy'")
        if vector:
            mask = np.asarray(info.get("_replay_action", np.ones(len(active), bool)))
            if not np.all(mask[active]):
                raise InputError("a sub-environment's step did not report "
                                 "info['replay_action'] (replay_actions='env')")
            out = np.asarray(reported, dtype=np.float32).copy()
        else:
            out = np.asarray(reported, dtype=np.float32)[None]
        if out.shape != action.shape:
            raise InputError(f"info['replay_action'] must have the action's shape "
                             f"{self.action_shape}, got {out.shape[1:]}")
        if vector:
            out[~active] = action[~active]
        return out

    def _online_update(
        self, replay: _Replay, offline: TransitionBuffer | None, ratio: float,
        size: int | None = None,
    ) -> None:
        size = self.config.batch_size if size is None else size
        n_off = int(round(ratio * size)) if offline is not None else 0
        batch = replay.sample(size - n_off, self._rng, self.device)
        if offline is not None and n_off > 0:
            off = offline.sample(n_off, self.generator)
            batch = {k: torch.cat([batch[k], off[k]]) for k in batch}
        self.update_sampled(batch)
