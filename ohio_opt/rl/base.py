"""The training loop, checkpoints and acting, shared by every algorithm.

An algorithm subclasses :class:`OfflineAlgorithm`, builds its networks in ``_build``
(with :meth:`~OfflineAlgorithm.build_actor_critic` for an actor and twin critics), hands
its one optimiser, clip groups and polyak pairs to
:meth:`~OfflineAlgorithm.configure_optimizer` (or
:meth:`~OfflineAlgorithm.actor_critic_optimizer`) and implements
``_losses(batch) -> (loss, metrics)``: one scalar
whose terms each reach only their own parameters (targets are detached), so one backward
pass and one fused Adam step serve every network. Metrics stay tensors inside the loop
and are converted to floats (one host transfer) only every ``log_interval`` updates.
With ``compile=True`` the loss computation goes through ``torch.compile``; with
``precision="bfloat16"`` it runs under ``torch.autocast`` (bfloat16 matmuls, float32
parameters, optimiser state and network outputs), which AMX/AVX-512-BF16 CPUs run several
times faster.

``fit(..., validate=score, validate_every=K)`` scores the learner with ``score(self)`` (a
callable returning one float, e.g. the mean return of a few held-out validation episodes)
before the first update, every ``K`` updates and after the last, and appends
``[update, score]`` to :attr:`~OfflineAlgorithm.validation_curve`, which checkpoints keep.
Without ``validate`` the loop does nothing more than before.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ohio_opt._validation import positive_int
from ohio_opt.agent import ActionSupport
from ohio_opt.errors import InputError
from ohio_opt.rl.networks import Graph, NetworkConfig, make_critic
from ohio_opt.rl.policies import Actor
from ohio_opt.rl.utils import (
    OBSERVATION_STATISTICS,
    TRANSITION_FIELDS,
    MetricsWriter,
    ObservationNormalizer,
    TransitionBuffer,
    as_shape,
    atomic_torch_save,
    clip_grad_norm,
    polyak_update,
    seed_everything,
)

__all__ = ["CommonConfig", "TDConfig", "OfflineAlgorithm"]

logger = logging.getLogger(__name__)

#: Version of the checkpoint layout, checked on load.
CHECKPOINT_FORMAT = 1


@dataclasses.dataclass(frozen=True)
class CommonConfig:
    """Settings every algorithm has."""

    # Transitions per gradient update.
    batch_size: int = 256
    # Seed of parameter initialisation, batch sampling and action noise.
    seed: int = 0
    # Standardise observations with dataset statistics (kept in the checkpoint).
    normalize_observations: bool = True
    # "entry": a mean and std per observation entry; "feature": per feature (last axis),
    # pooled over the nodes of graph observations, so that they move to another graph.
    observation_statistics: Literal["entry", "feature"] = "entry"
    # Global gradient-norm clip per parameter group; None disables clipping.
    grad_clip_norm: float | None = None
    # Architecture shared by the actor and every critic.
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)
    # Updates between metric collections (the only host syncs of the training loop).
    log_interval: int = 1000
    # Torch device.
    device: str = "cpu"
    # Run the loss computation through torch.compile (~50 s first compile). Measured on a
    # 2-core CPU: IQL 1.2-1.4x faster, CQL 2x slower (inductor's matmuls lose to MKL's).
    compile: bool = False
    # "float32", or "bfloat16" for mixed precision (autocast matmuls, float32 outputs).
    precision: Literal["float32", "bfloat16"] = "float32"

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise InputError(f"batch_size must be at least 1; got {self.batch_size}")
        if self.grad_clip_norm is not None and self.grad_clip_norm <= 0:
            raise InputError(f"grad_clip_norm must be positive or None; got {self.grad_clip_norm}")
        if self.precision not in ("float32", "bfloat16"):
            raise InputError(
                f"precision must be 'float32' or 'bfloat16'; got {self.precision!r}"
            )
        if self.log_interval < 1:
            raise InputError(f"log_interval must be at least 1; got {self.log_interval}")
        check_device(self.device)
        if self.observation_statistics not in OBSERVATION_STATISTICS:
            raise InputError(
                f"observation_statistics must be one of {OBSERVATION_STATISTICS}; got "
                f"{self.observation_statistics!r}"
            )
        if isinstance(self.network, Mapping):
            network = dict(self.network)
            network["hidden_dims"] = tuple(network.get("hidden_dims", (256, 256)))
            object.__setattr__(self, "network", NetworkConfig(**network))


@dataclasses.dataclass(frozen=True)
class TDConfig(CommonConfig):
    """Settings of the algorithms that learn critics by temporal differences."""

    # Discount factor (0.99 robotics and supply chain, 0.97 vehicle routing).
    discount: float = 0.99
    # Rewards are multiplied by this before any loss (the paper: 0.1 supply chain, 0.01 routing).
    reward_scale: float = 1.0
    # Polyak rate of the target critics.
    target_update_rate: float = 0.005
    # Number of Q-networks in the critic ensemble (targets use their minimum).
    n_critics: int = 2
    # Learning rate of the policy.
    actor_learning_rate: float = 3e-4
    # Learning rate of the critics (and of IQL's value function).
    critic_learning_rate: float = 3e-4
    # Gradient-norm clip of the actor's group alone (math.inf: unclipped); None uses
    # grad_clip_norm, which then also clips the critics' group.
    actor_grad_clip_norm: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.reward_scale <= 0:
            raise InputError(f"reward_scale must be positive; got {self.reward_scale}")
        if not 0.0 <= self.discount <= 1.0:
            raise InputError(f"discount must lie in [0, 1]; got {self.discount}")
        if not 0.0 < self.target_update_rate <= 1.0:
            raise InputError(
                f"target_update_rate must lie in (0, 1]; got {self.target_update_rate}"
            )
        if self.n_critics < 1:
            raise InputError(f"n_critics must be at least 1; got {self.n_critics}")
        if self.actor_grad_clip_norm is not None and not self.actor_grad_clip_norm > 0:
            raise InputError("actor_grad_clip_norm must be positive (math.inf: unclipped) or "
                             f"None; got {self.actor_grad_clip_norm}")


def check_device(device: str) -> torch.device:
    """The torch device named ``device``; an ``InputError`` for a name torch does not know
    or a CUDA device when torch sees no GPU."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"device must be a torch device name such as 'cpu' or 'cuda'; got "
                         f"{device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} asked for but torch sees no CUDA GPU; use "
                         "device='cpu'")
    return dev


def check_validation(validate: Any, every: int | None, unit: str) -> None:
    """Refuse a ``validate`` that is not callable or lacks a positive ``validate_every``."""
    if validate is None:
        return
    if not callable(validate):
        raise InputError(f"validate must be a callable learner -> float; got "
                         f"{type(validate).__name__}")
    if every is None:
        raise InputError(f"validate needs validate_every, the {unit} between two "
                         "validations")
    positive_int(every, "validate_every", hint=f" (a number of {unit})")


def _config_to_dict(config: CommonConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


class OfflineAlgorithm(abc.ABC):
    """Base class of BC, IQL, CQL and SAC.

    Parameters
    ----------
    config
        The algorithm's config dataclass (``None`` gives the defaults).
    observation_shape, action_shape
        Shapes of one observation and one action, as tuples, ints or gymnasium ``Box``es.
    graph
        The node graph for ``gcn`` / ``mpnn`` encoders.
    capacity
        Upper bound of actions for a ``beta`` head.
    action_edges
        ``(origins, destinations)`` node indices when each action entry belongs to an edge
        (an edge-wise actor over a graph encoder; see :class:`~ohio_opt.rl.policies.Actor`).
    """

    config_class: ClassVar[type[CommonConfig]] = CommonConfig
    #: Modules saved in checkpoints, by attribute name.
    module_names: ClassVar[tuple[str, ...]] = ("actor",)
    #: The buffer fields ``_losses`` reads; ``fit`` samples (and normalises) only these.
    #: None: every field.
    batch_fields: ClassVar[tuple[str, ...] | None] = None
    #: True for an algorithm that learns by acting in an environment (SAC's
    #: ``train_online``), False for one trained on a dataset with ``fit``.
    trains_online: ClassVar[bool] = False
    actor: Actor
    _optimizer: torch.optim.Optimizer

    def __init__(
        self,
        config: CommonConfig | None = None,
        observation_shape: Any = None,
        action_shape: Any = None,
        graph: Graph | None = None,
        capacity: float | np.ndarray | None = None,
        action_edges: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        config = self.config_class() if config is None else config
        if not isinstance(config, self.config_class):
            raise InputError(
                f"{type(self).__name__} needs a {self.config_class.__name__}; "
                f"got {type(config).__name__}"
            )
        if observation_shape is None or action_shape is None:
            raise InputError(f"{type(self).__name__} needs observation_shape and action_shape")
        self.config = config
        self.observation_shape = as_shape(observation_shape, "observation_shape")
        self.action_shape = as_shape(action_shape, "action_shape")
        self.graph = graph
        self.capacity = capacity
        self.action_edges = action_edges
        self.device = torch.device(config.device)
        self.generator = seed_everything(config.seed)
        self.normalizer = ObservationNormalizer(
            self.observation_shape, config.normalize_observations,
            config.observation_statistics,
        ).to(self.device)
        self.total_updates = 0
        self._fit_progress = 0
        #: ``[step, score]`` of every validation so far: ``fit``'s steps are total updates,
        #: ``SAC.train_online``'s episodes (see their ``validate`` argument); empty when
        #: nothing was validated. Saved in checkpoints.
        self.validation_curve: list[list[float]] = []
        self._reward_scale = (float(config.reward_scale) if isinstance(config, TDConfig)
                              else 1.0)
        self._clip_groups: list[tuple[list[nn.Parameter], float | None]] = []
        self._target_params: list[nn.Parameter] = []
        self._source_params: list[nn.Parameter] = []
        self._target_rate = (float(config.target_update_rate)
                             if isinstance(config, TDConfig) else 0.0)
        self._build()
        for name in self.module_names:
            getattr(self, name).to(self.device)
        self._loss_fn = torch.compile(self._losses) if config.compile else self._losses
        self._mixed = config.precision == "bfloat16"

    # -- to implement -------------------------------------------------------------------
    @abc.abstractmethod
    def _build(self) -> None:
        """Create the networks and ``self._optimizer``."""

    @abc.abstractmethod
    def _losses(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total loss of a preprocessed batch and metrics as 0-d tensors."""

    def _update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient update: backward, clipping per group, Adam step, polyak targets."""
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self._mixed):
            loss, metrics = self._loss_fn(batch)
        # zero_grad(set_to_none=True) without its profiling and dynamo wrappers (about
        # 0.15 ms per call, a tenth of a small update's non-matmul time).
        for param_group in self._optimizer.param_groups:
            for p in param_group["params"]:
                p.grad = None
        loss.backward()
        for group, max_norm in self._clip_groups:
            clip_grad_norm(group, max_norm)
        self._optimizer.step()
        if self._target_params:
            polyak_update(self._target_params, self._source_params, self._target_rate)
        return metrics

    # -- hooks --------------------------------------------------------------------------
    def _buffer_extras(self, dataset: Any, buffer_arrays: dict[str, np.ndarray]):
        """Extra per-transition arrays an algorithm needs (Cal-QL's returns-to-go)."""
        return {}

    def _td_config(self) -> TDConfig:
        if not isinstance(self.config, TDConfig):
            raise InputError(f"{type(self).__name__} has no critics: its config "
                             f"{type(self.config).__name__} is not a TDConfig")
        return self.config

    def build_actor_critic(self, head: str) -> None:
        """The actor with ``head``, the twin critics and their frozen polyak target
        (``self.actor``, ``self.critic``, ``self.critic_target``; a ``TDConfig`` gives the
        ensemble size)."""
        cfg = self._td_config()
        obs, act, net = self.observation_shape, self.action_shape, cfg.network
        self.actor = Actor(obs, act, net, head, self.graph, self.capacity, self.action_edges)
        self.critic = make_critic(obs, act, net, cfg.n_critics, self.graph)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)

    def configure_optimizer(
        self,
        optimizer: torch.optim.Optimizer,
        clip_groups: Sequence[Sequence[nn.Parameter]] = (),
        polyak: tuple[Sequence[nn.Parameter], Sequence[nn.Parameter]] | None = None,
        clip_norms: Sequence[float | None] | None = None,
    ) -> None:
        """Install the one optimiser of :meth:`update`.

        ``clip_groups`` are clipped separately before each step, group ``i`` to
        ``clip_norms[i]`` (default ``config.grad_clip_norm`` for all; None or ``inf``
        leaves a group unclipped); ``polyak = (targets, sources)`` are moved toward their
        sources by ``target_update_rate`` after it.
        """
        self._optimizer = optimizer
        norms = ([self.config.grad_clip_norm] * len(clip_groups) if clip_norms is None
                 else list(clip_norms))
        if len(norms) != len(clip_groups):
            raise InputError(f"clip_norms needs one norm per clip group ({len(clip_groups)}), "
                             f"got {len(norms)}")
        self._clip_groups = [(list(group), norm)
                             for group, norm in zip(clip_groups, norms, strict=True)]
        if polyak is None:
            self._target_params, self._source_params = [], []
        else:
            self._target_params, self._source_params = list(polyak[0]), list(polyak[1])

    def actor_critic_optimizer(
        self,
        actor: torch.nn.Module,
        critic: torch.nn.Module,
        critic_target: torch.nn.Module,
        scalars: Sequence[tuple[Any, bool, float]] = (),
    ) -> None:
        """One fused Adam over critics, actor and learnable scalars (temperatures).

        ``scalars`` holds ``(module with log_value, learnable, learning rate)``; a scalar
        that is not learned is frozen. Also sets the clip groups (critics, actor) and the
        polyak pairs (target critics toward the critics).
        """
        cfg = self._td_config()
        critic_params = list(critic.parameters())
        actor_params = list(actor.parameters())
        groups: list[dict[str, Any]] = [
            {"params": critic_params, "lr": cfg.critic_learning_rate},
            {"params": actor_params, "lr": cfg.actor_learning_rate},
        ]
        for scalar, learnable, lr in scalars:
            if learnable:
                groups.append({"params": [scalar.log_value], "lr": lr})
            else:
                scalar.requires_grad_(False)
        self.configure_optimizer(torch.optim.Adam(groups, fused=True),
                                 [critic_params, actor_params],
                                 (list(critic_target.parameters()), critic_params),
                                 clip_norms=self.critic_actor_clip_norms())

    def critic_actor_clip_norms(self) -> list[float | None]:
        """Gradient-norm clips of the ``[critics, actor]`` clip groups: ``grad_clip_norm``
        for both, the actor's replaced by ``actor_grad_clip_norm`` where given."""
        cfg = self._td_config()
        actor = cfg.grad_clip_norm if cfg.actor_grad_clip_norm is None else cfg.actor_grad_clip_norm
        return [cfg.grad_clip_norm, actor]

    @property
    def action_support(self) -> ActionSupport:
        """The set the actor's actions live in (its head's ``support``): ``[-1, 1]`` for
        tanh-Gaussian, deterministic and Gaussian heads, the simplex for a Dirichlet,
        ``[0, capacity]`` for a Beta. Datasets encode targets with it and agents decode
        actions with it."""
        return self.actor.head.support

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        return self._optimizer

    # -- training -----------------------------------------------------------------------
    def _preprocess(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        for key, value in batch.items():
            out[key] = torch.as_tensor(value, dtype=torch.float32, device=self.device)
        for key in ("observations", "actions", "rewards", "next_observations", "terminals"):
            if key not in out:
                raise InputError(f"batch has no '{key}'; a batch needs transition fields")
        out["observations"] = self.normalizer(out["observations"])
        out["next_observations"] = self.normalizer(out["next_observations"])
        out["rewards"] = out["rewards"].reshape(-1) * self._reward_scale
        out["terminals"] = out["terminals"].reshape(-1)
        return out

    def update(self, batch: Mapping[str, Any]) -> dict[str, float]:
        """One gradient update on ``batch``; returns its metrics as floats.

        ``batch`` maps ``observations, actions, rewards, next_observations, terminals``
        (numpy arrays or tensors, raw: normalisation and reward scaling happen here).
        """
        metrics = self._update(self._preprocess(batch))
        self.total_updates += 1
        return self._to_floats(metrics)

    def update_sampled(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One gradient update on a batch drawn from a :class:`TransitionBuffer` (float
        tensors on the device, raw: normalisation and reward scaling happen here);
        returns its metrics as tensors (no host sync) and counts the update."""
        metrics = self._update(self._prepare_sampled(batch))
        self.total_updates += 1
        return metrics

    @staticmethod
    def _to_floats(metrics: Mapping[str, torch.Tensor]) -> dict[str, float]:
        if not metrics:
            return {}
        values = torch.stack([v.detach().float().reshape(()) for v in metrics.values()])
        return dict(zip(metrics.keys(), values.tolist(), strict=True))

    def make_buffer(self, dataset: Any) -> TransitionBuffer:
        """Hold ``dataset`` as tensors on the device (validating fields and shapes)."""
        buffer = TransitionBuffer(
            dataset, self.observation_shape, self.action_shape, self.device,
            fields=TRANSITION_FIELDS if self.batch_fields is None else self.batch_fields,
        )
        extras = self._buffer_extras(dataset, buffer.numpy)
        for name, arr in extras.items():
            buffer.add_field(name, arr)
        return buffer

    def fit(
        self,
        dataset: Any,
        steps: int,
        *,
        checkpoint_path: str | os.PathLike[str] | None = None,
        checkpoint_interval: int | None = None,
        metrics_path: str | os.PathLike[str] | None = None,
        progress: bool = True,
        sample_weights: Any = None,
        validate: Callable[[Any], float] | None = None,
        validate_every: int | None = None,
    ) -> list[dict[str, float]]:
        """Train for ``steps`` gradient updates on ``dataset``.

        Parameters
        ----------
        dataset
            A ``HighLevelDataset`` or any object / mapping with the transition fields.
        steps
            Updates in this run. With ``checkpoint_path`` pointing at a checkpoint written
            by an interrupted run, training resumes there and the updates already done
            count toward ``steps``.
        checkpoint_path, checkpoint_interval
            Where and how often (in updates; default ``log_interval``) to checkpoint.
            Writes are atomic (temporary file and ``os.replace``).
        metrics_path
            CSV file receiving one row of metrics every ``log_interval`` updates.
        progress
            Show a tqdm progress bar.
        sample_weights
            Optional ``(N,)`` non-negative per-transition weights: batches draw each
            transition with probability proportional to its weight, which weights its loss
            terms (BC's, IQL's and the others') by it in expectation; for instance
            ``HighLevelDataset.confidence_weights()`` to trust confidently recovered goals
            more. None: uniform.
        validate, validate_every
            ``validate(self) -> float`` scores the learner (e.g. the mean return of a few
            validation episodes, never the evaluation ones); it is called before the first
            update (unless :attr:`validation_curve` already ends at the current update),
            every ``validate_every`` updates of this run and after the last, each score
            appended to :attr:`validation_curve` as ``[total_updates, score]`` before that
            update's checkpoint is written (so a resumed run keeps the curve). It must not
            change the learner; acting with ``act`` draws no random numbers of training.

        Returns
        -------
        list of dict
            The logged metric rows (each with ``step``).
        """
        if steps < 0:
            raise InputError(f"steps must be non-negative; got {steps}")
        check_validation(validate, validate_every, "updates")
        cfg = self.config
        self._fit_progress = 0
        if checkpoint_path is not None and Path(checkpoint_path).exists():
            self.load(checkpoint_path)
            logger.info("resumed from %s at update %d", checkpoint_path, self._fit_progress)
        elif self.total_updates == 0:
            self.normalizer.fit(_get(dataset, "observations"))
        buffer = self.make_buffer(dataset)
        buffer.set_sample_weights(sample_weights)
        writer = MetricsWriter(metrics_path) if metrics_path is not None else None
        interval = checkpoint_interval or cfg.log_interval
        history: list[dict[str, float]] = []
        remaining = steps - self._fit_progress
        bar = tqdm(total=steps, initial=self._fit_progress, disable=not progress,
                   desc=type(self).__name__, leave=False)
        if validate is not None and (not self.validation_curve
                                     or self.validation_curve[-1][0] < self.total_updates):
            self.record_validation(self.total_updates, validate)
        for _ in range(max(0, remaining)):
            batch = buffer.sample(cfg.batch_size, self.generator, self.batch_fields)
            metrics = self._update(self._prepare_sampled(batch))
            self.total_updates += 1
            self._fit_progress += 1
            bar.update(1)
            done = self._fit_progress
            if done % cfg.log_interval == 0 or done == steps:
                row = {"step": float(self.total_updates), **self._to_floats(metrics)}
                history.append(row)
                if writer is not None:
                    writer.write(row)
                bar.set_postfix({k: f"{v:.3g}" for k, v in list(row.items())[1:4]})
                logger.info("update %d: %s", self.total_updates, row)
            if validate is not None and (done % int(validate_every or 1) == 0 or done == steps):
                self.record_validation(self.total_updates, validate)
            if checkpoint_path is not None and (done % interval == 0 or done == steps):
                self.save(checkpoint_path)
        bar.close()
        return history

    def record_validation(self, step: int, validate: Callable[[Any], float]) -> float:
        """Score the learner with ``validate(self)`` and append ``[step, score]`` to
        :attr:`validation_curve`; returns the score."""
        score = validate(self)
        try:
            value = float(score)
        except (TypeError, ValueError) as exc:
            raise InputError(f"validate returned {score!r}; it must return one number, the "
                             "learner's validation score") from exc
        if not np.isfinite(value):
            raise InputError(f"validate returned {value} at step {step}; it must return a "
                             "finite score (check the validation episodes)")
        self.validation_curve.append([int(step), value])
        logger.info("validation at %d: %.6g", step, value)
        return value

    def _prepare_sampled(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        # Buffer batches are already float tensors on the device; an algorithm's
        # batch_fields may leave out the next observations and the rewards.
        batch["observations"] = self.normalizer(batch["observations"])
        if "next_observations" in batch:
            batch["next_observations"] = self.normalizer(batch["next_observations"])
        if self._reward_scale != 1.0 and "rewards" in batch:
            batch["rewards"] = batch["rewards"] * self._reward_scale
        return batch

    # -- acting -------------------------------------------------------------------------
    def act(self, observations: Any, deterministic: bool = True) -> np.ndarray:
        """Actions for one observation ``observation_shape`` or a batch ``(B, *shape)``."""
        obs = torch.as_tensor(np.asarray(observations), dtype=torch.float32, device=self.device)
        single = tuple(obs.shape) == self.observation_shape
        if single:
            obs = obs.unsqueeze(0)
        if tuple(obs.shape[1:]) != self.observation_shape:
            raise InputError(
                f"observations have shape {tuple(obs.shape)}; expected {self.observation_shape} "
                f"or (batch, *{self.observation_shape})"
            )
        with torch.inference_mode():
            obs = self.normalizer(obs)
            if deterministic:
                actions = self.actor(obs)
            else:
                actions = self.actor.sample_action(obs)  # no log-probability
            out = actions.cpu().numpy()
        return out[0] if single else out

    # -- checkpoints --------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: modules, optimiser, counters, RNG states."""
        return {
            "format": CHECKPOINT_FORMAT,
            "algorithm": type(self).__name__,
            "config": _config_to_dict(self.config),
            "observation_shape": list(self.observation_shape),
            "action_shape": list(self.action_shape),
            "modules": {name: getattr(self, name).state_dict() for name in self.module_names},
            "normalizer": self.normalizer.state_dict(),
            "optimizer": self._optimizer.state_dict(),
            "extra": self._extra_state(),
            "total_updates": self.total_updates,
            "fit_progress": self._fit_progress,
            "validation_curve": [list(point) for point in self.validation_curve],
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
        }

    def _extra_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        return None

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict`; refuses one from another algorithm or shape."""
        if state.get("algorithm") != type(self).__name__:
            raise InputError(
                f"checkpoint holds a {state.get('algorithm')} algorithm, not a "
                f"{type(self).__name__}; load it with that class"
            )
        shapes = (tuple(state["observation_shape"]), tuple(state["action_shape"]))
        if shapes != (self.observation_shape, self.action_shape):
            raise InputError(
                f"checkpoint has observation/action shapes {shapes}, this algorithm "
                f"{(self.observation_shape, self.action_shape)}"
            )
        for name in self.module_names:
            getattr(self, name).load_state_dict(state["modules"][name])
        self.normalizer.load_state_dict(state["normalizer"])
        self._optimizer.load_state_dict(state["optimizer"])
        self._load_extra_state(state["extra"])
        self.total_updates = int(state["total_updates"])
        self._fit_progress = int(state["fit_progress"])
        # Checkpoints written before the validation hook have no curve.
        self.validation_curve = [[int(s), float(v)] for s, v in
                                 state.get("validation_curve", [])]
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write a checkpoint atomically (temporary file, then ``os.replace``)."""
        atomic_torch_save(self.state_dict(), path)

    def load(self, path: str | os.PathLike[str]) -> None:
        """Load a checkpoint written by :meth:`save` into this algorithm."""
        state = torch.load(path, map_location=self.device, weights_only=True)
        self.load_state_dict(state)

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike[str],
        graph: Graph | None = None,
        capacity: float | np.ndarray | None = None,
        action_edges: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> OfflineAlgorithm:
        """Rebuild an algorithm (config and shapes) from a checkpoint and load it."""
        state = torch.load(path, map_location="cpu", weights_only=True)
        config = cls.config_class(**state["config"])
        algo = cls(config, tuple(state["observation_shape"]), tuple(state["action_shape"]),
                   graph=graph, capacity=capacity, action_edges=action_edges)
        algo.load_state_dict(state)
        return algo


def _get(dataset: Any, name: str) -> np.ndarray:
    if isinstance(dataset, Mapping):
        return np.asarray(dataset[name])
    return np.asarray(getattr(dataset, name))
