"""Learned rebalancing agents: OHIO (goal shares through the rebalancing LP) and E2E (flows).

Both read the ``(n, 13)`` node features through the same backbone, one GCN layer with a
residual over the scenario's ``topology_graph`` followed by a per-node MLP
(``NetworkConfig(encoder="gcn")``), and both are trained offline with ``ohio_opt.rl``'s
BC, IQL or CQL. The GCN layer keeps the 13 input features (``graph_width``) and adds
its input back (a residual), as the research code's ``GCNConv(13, 13)`` plus input does,
so that a station's own features reach the per-node MLP unmixed with its neighbours'.

**OHIO.** The high-level action is the relabelled goal as shares of the idle fleet
(:func:`~.collect.goal_fractions`, one per station). BC and IQL use a Dirichlet head over
stations (BC regresses the Dirichlet mean by squared error, IQL weights its
log-likelihood). Each learner's ``action_support`` (simplex for the Dirichlet, ``[-1, 1]``
for tanh heads) encodes the targets and decodes its goals. Deployed through
``oo.HierarchicalAgent`` (horizon 1) over :class:`~.controller.GoalController`: shares
times the idle fleet, largest-remainder rounding to integer counts, rebalancing LP.

*OHIO CQL* is by default (``AgentSettings.ohio_cql="research"``,
:data:`OHIO_CQL_OVERRIDES`) the research code's (its ``CQL.py`` run as ``main_CQL.py``
with its defaults): a Dirichlet over stations (the shares as they are; deterministic
action the Dirichlet mean), min-Q weight 1 without Lagrange, a fixed entropy temperature
0.3 in the actor loss and no entropy term in the target, rewards times 0.1, discount
0.97, learning rates 1e-4 / 3e-4, polyak 0.995, the critics' gradient norm clipped at 200
(the actor's not), batch 100; 10 actions per proposal, the random ones drawn uniformly on
the simplex (a Dirichlet with concentrations one) and weighted by that density,
``log Γ(n)``, the policy's at ``s`` and ``s'`` by their Dirichlet log-densities, the
data action's Q subtracted; and the logsumexp rows of that code's tiled batch (CQL's
``sample_layout="tiled"``: a row pools one sample of each proposal at 10 states of the
batch, not the 30 samples of one state); and the raw inputs (the env's 13 features
times 0.01, not standardised). What stays ours: the concentration floor (softplus plus
1e-3, there 1e-20), one clip over both critics' gradients (there one per critic) in one
joint step of critics and actor (there the critics step first and the actor loss reads
the updated critics), and the logsumexp's constant ``log(3 N)`` (no effect on the
gradients). *Ours* (``ohio_cql="ours"``, :data:`OURS_OHIO_CQL_OVERRIDES`, which the
``quick`` and ``reduced`` records used): a tanh-Gaussian on ``[-1, 1]`` (the shares mapped
to ``2 s - 1``, the uniform proposal on that box), min-Q weight 0.3, rewards times 0.01,
per-state logsumexp rows, and ``ohio_opt.rl`` CQL's defaults otherwise (the entropy
temperature tuned from 1, no entropy in the backup either, no gradient clipping).

**E2E** (the research code's end-to-end baseline, Table 4's E2E columns). The action is one
entry per ordered pair of stations, all ``n^2`` pairs self-loops included, in the research
simulator's edge-list order (:func:`count_edges`): the number of vehicles to send along it,
absolute counts. BC and IQL use ``ohio_opt.rl``'s ``"softplus_gaussian"`` head on the
edge-wise actor (``action_edges``): per pair, ``[h_i, h_j]`` of the GCN embeddings through
two leaky-ReLU layers, then a Gaussian with mean ``softplus(mu)`` and a state-dependent
log-std clamped to ``[-20, 2]``. BC maximises the Gaussian log-likelihood at learning rate
1e-4 on a cosine schedule of half-period 10,000 updates (the research code's
``CosineAnnealingLR(T_max=10000)``); IQL keeps its constant rates. The inputs are the env's
features as they are (the raw 13 features times 0.01: no standardisation). Datasets
(:func:`e2e_dataset`): the applied counts on the ``n^2`` pairs, the self-loops holding the
vehicles INF and DTV assigned to their own station; rows whose action is all zero are
dropped (as the research code does on loading), and so is each episode's last step (the
research code stores none), and each transition's reward is the next step's matching profit
minus this step's rebalancing cost (the research code's ``pax(t+1) + reb(t)``, its ``reb``
being minus the cost: :func:`research_rewards`). Deployed (:class:`EdgeCounts`) by
*sampling* the policy (the research test calls it with ``deterministic=False``),
``max(0, int(a))`` per pair, then the research simulator's cap: pair by pair in the
edge-list order, each move is cut to the origin's vehicles still idle, self-loops skipped.

The research code's E2E CQL and SAC (its ``CQL_e2e.py`` / ``main_CQL_e2e.py`` and
``sac_e2e.py`` / ``main_SAC_e2e.py``) use the same actor with the scale itself a
softplus (no log-std, no clamp): ``ohio_opt.rl``'s ``"softplus_scale_gaussian"`` head.
*CQL* (``make_learner("E2E", "CQL")``, :data:`E2E_CQL_OVERRIDES`): discount 0.97, rewards
times 0.1, learning rates 1e-4 / 3e-4, min-Q weight 5 without Lagrange, 10 sampled
actions per proposal, fixed entropy temperature 0.3 with no entropy term in the backup,
polyak 0.995, the critics' gradient norm clipped at 200 (the actor's not), batch 100. It
trains on the counts divided by 10 and deploys ten times its (sampled) actions
(:data:`E2E_ACTION_UNIT`, :class:`EdgeCounts`' ``unit``), keeps the all-zero rows (its
loader does not drop them, unlike IQL's), and draws its uniform proposal on ``[0, V]``
per pair, ``V`` the fleet over 10, weighted by that code's constant log-density
``V log(1/2)`` (:func:`e2e_random_actions`; CQL's ``random_action_low`` / ``_high`` /
``random_log_density``); its logsumexp rows are those of its tiled batch, as the OHIO
CQL's (``sample_layout="tiled"``: the batch repeated 10 times, each output viewed as
``(batch, 10)``). *SAC* (``make_sac(kind="E2E")``, :data:`E2E_SAC_OVERRIDES`,
trained online by :func:`train_sac` in :func:`make_env`'s env with per-pair counts on
``[0, inf)`` through :class:`EdgeCounts`): discount 0.99, rewards times 0.1, learning
rates 1e-4 / 4e-3, fixed temperature 0.3, polyak 0.995, gradient norms clipped at 500
(critics) and 10 (actor), batch 100, the policy sampled from the first step (SAC's
``warmup_actions="policy"``) and learning from :data:`E2E_SAC_WARMUP_STEPS` on (the
seventh episode), sampled at test. What stays ours: the critics are ``ohio_opt.rl``'s
graph critics (the flattened GCN embedding with all ``n^2`` counts) where the research
critics score each pair from ``[h_i, h_j, a_ij]`` and sum over pairs; SAC's reward is the
env's step profit ``pax(t) - reb(t)`` where that code's online loop uses
``pax(t+1) - reb(t)``; SAC trains at the step length of the preset's ``train_step``
(``experiment``: the research ``"research"`` trains at 3-minute steps in both cities and
tests at the city's, as that script does). As there, SAC's replay keeps the
counts decoded, ``max(0, int(a))`` (:class:`ReportedCounts`, SAC's
``replay_actions="env"``).

**E2E (shares)** (ours, a named variant with its own columns). The action is one entry per
edge ``i -> j`` (``i != j``): the share of station ``i``'s idle vehicles sent along it,
``p_ij = f_ij / q_i`` (0 where ``q_i = 0``), mapped to ``2 p - 1``. The learners get the
same edge-wise actor with a Gaussian head (tanh mean, state-independent scale) for BC /
IQL and a tanh-Gaussian for CQL and SAC; BC by squared error at 1e-3; inputs standardised
as OHIO's; all rows kept, the step's profit as reward. Deployed deterministically through
:class:`EdgeFlows`: ``p = (a + 1) / 2`` clipped to ``[0, 1]``; a station whose shares sum
above one has them divided by the sum (outflow <= idle vehicles); flows are
``floor(p_ij q_i)``. This parameterisation scores far above the research code's E2E on
the same datasets, which is why it is kept beside it.

Observations (OHIO and E2E (shares)): the env's features (scaled by 0.01, the research
code's input) are standardised per feature *column* with the mean and standard deviation
pooled over the dataset's stations and steps: every learner is built with
``observation_statistics="feature"``, so the statistics live in its normaliser (and its
checkpoint) and do not depend on the number of stations (an NYC policy keeps them on
Shenzhen). Pooled columns keep the inputs of order one where per-entry statistics would divide a
feature that is constant at one station (e.g. idle vehicles under INF) by a floored
standard deviation.

**SAC online.** All three families are also trained online from scratch with ``ohio_opt.rl``'s
SAC (:func:`make_sac`: ``ohio_opt.rl.make_learner("SAC", ...)`` with this domain's
settings; :func:`train_sac`: ``ohio_opt.rl.train_from_scratch``) in :func:`make_env`'s
environment: the core's
``ohio_opt.envs.GoalConditionedEnv`` over the simulator with the agent's low-level map
(OHIO: the goal shares through the rebalancing LP; E2E (shares): the edge shares through
:class:`EdgeFlows`; E2E: the counts through :class:`EdgeCounts`), under
``ohio_opt.envs.SupportActionEnv`` (``2 s - 1`` / ``2 p - 1``; E2E's counts as they are),
the path of the deployed agents. Uniform random actions (E2E: the policy's) for
``warmup_steps`` env steps, then one update per step; no dataset is needed, so SAC is
trained per city. :func:`make_vector_env` runs several episodes side by side
(``train_sac(..., num_envs=N)``), with the same one update per transition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

import ohio_opt as oo
from ohio_opt._validation import positive_int, real
from ohio_opt.agent import ActionSupport, HierarchicalAgent, support_of
from ohio_opt.envs import GoalConditionedEnv, SupportActionEnv
from ohio_opt.errors import InputError
from ohio_opt.evaluate import evaluate
from ohio_opt.rl import (
    ALGORITHMS,
    SAC,
    FineTuneSchedule,
    Graph,
    NetworkConfig,
    train_from_scratch,
    vector_env,
)
from ohio_opt.rl import make_learner as build_learner
from ohio_opt.rl.base import check_device
from ohio_opt.rl.diagnostics import head_statistics
from ohio_opt.rl.utils import seeded_torch

from .collect import SEED_STRIDE, controller_state, goal_fractions, node_features
from .controller import GoalController
from .env import N_FEATURES, VehicleRoutingEnv
from .scenario import OHIO_CQLS, REWARDS, Scenario

__all__ = [
    "ALGOS",
    "KINDS",
    "AgentSettings",
    "ALGOS_OF",
    "E2E_BC_LEARNING_RATE",
    "E2E_BC_COSINE_PERIOD",
    "E2E_CQL_OVERRIDES",
    "OHIO_CQL_OVERRIDES",
    "OURS_OHIO_CQL_OVERRIDES",
    "OHIO_CQLS",
    "E2E_SAC_OVERRIDES",
    "E2E_SAC_WARMUP_STEPS",
    "E2E_ACTION_UNIT",
    "E2E_KEEPS_IDLE_ROWS",
    "e2e_action_unit",
    "e2e_random_actions",
    "EdgeFlows",
    "EdgeCounts",
    "ReportedCounts",
    "count_edges",
    "counts_to_flows",
    "ohio_dataset",
    "e2e_dataset",
    "shares_dataset",
    "research_rewards",
    "family_dataset",
    "REWARDS",
    "edge_shares",
    "shares_to_flows",
    "make_learner",
    "make_agent",
    "agent_returns",
    "make_env",
    "make_vector_env",
    "make_sac",
    "train_sac",
    "SAC_WARMUP_STEPS",
    "head_diagnostics",
    "fit_with_diagnostics",
]

ALGOS = ("BC", "IQL", "CQL")
"""Offline algorithms of Table 4 (SAC, online, is built by :func:`make_sac`)."""
SAC_WARMUP_STEPS = 100
"""Env steps of uniform random actions before SAC trained from scratch starts learning."""
KINDS = ("E2E", "E2E (shares)", "OHIO")
"""Agent families of Table 4: the research code's E2E, our E2E (shares), OHIO."""
ALGOS_OF: dict[str, tuple[str, ...]] = {"E2E": ALGOS, "E2E (shares)": ALGOS, "OHIO": ALGOS}
"""Offline algorithms built for each family."""
E2E_BC_LEARNING_RATE = 1e-4
"""BC's learning rate for the research code's E2E."""
E2E_BC_COSINE_PERIOD = 10_000
"""Half-period (updates) of the cosine schedule of the research code's E2E BC."""
E2E_CQL_OVERRIDES: dict[str, Any] = dict(
    head="softplus_scale_gaussian", discount=0.97, reward_scale=0.1,
    actor_learning_rate=1e-4, critic_learning_rate=3e-4, conservative_weight=5.0,
    num_sampled_actions=10, lagrange=False, initial_temperature=0.3,
    autotune_temperature=False, backup_entropy=False, target_update_rate=0.005,
    grad_clip_norm=200.0, actor_grad_clip_norm=math.inf, sample_layout="tiled")
"""``ohio_opt.rl`` CQL settings of the research code's E2E CQL (its
``CQL_e2e.py`` / ``main_CQL_e2e.py``): softplus mean and softplus scale, discount 0.97,
reward scale 0.1, learning rates 1e-4 (actor) / 3e-4 (critics), min-Q weight 5, 10
sampled actions, no Lagrange, fixed entropy temperature 0.3, no entropy in the backup,
polyak 0.995, critics' gradient norm clipped at 200 and the actor's not, and the
logsumexp rows of its tiled batch (``sample_layout="tiled"``, as the OHIO CQL's); the
uniform proposal is :func:`e2e_random_actions`' (per city)."""
OHIO_CQL_OVERRIDES: dict[str, Any] = dict(
    head="dirichlet", discount=0.97, reward_scale=0.1, actor_learning_rate=1e-4,
    critic_learning_rate=3e-4, conservative_weight=1.0, num_sampled_actions=10,
    lagrange=False, initial_temperature=0.3, autotune_temperature=False,
    backup_entropy=False, target_update_rate=0.005, grad_clip_norm=200.0,
    actor_grad_clip_norm=math.inf, sample_layout="tiled", normalize_observations=False)
"""``ohio_opt.rl`` CQL settings of the research code's OHIO CQL (its ``CQL.py`` run by
``main_CQL.py`` with its defaults): a Dirichlet over stations, discount 0.97, reward scale
0.1, learning rates 1e-4 (actor) / 3e-4 (critics), min-Q weight 1, 10 sampled actions,
no Lagrange, fixed entropy temperature 0.3 with no entropy in the backup, polyak 0.995,
critics' gradient norm clipped at 200 and the actor's not, and the logsumexp rows of its
tiled batch (``sample_layout="tiled"``); the uniform proposal is CQL's on the simplex (the
research code's uniform Dirichlet, log-density ``log Γ(n)``); the inputs the env's features
as they are (the raw 13 features times 0.01, ``normalize_observations=False``). Not yet
shown to reproduce the paper: at width 64 on NYC INF its deployed score falls from 85 to
17 within 20,000 updates (from 83 to 14 within 4,000 with standardised inputs) while its
critics' values are still rising, where the paper reports 93.0; a line-by-line replica of
the research code's update falls the same way on these data
(``results/vehicle_routing/README.md``, presets ``curves`` and ``curves-cql``)."""
OURS_OHIO_CQL_OVERRIDES: dict[str, Any] = dict(
    discount=0.97, reward_scale=0.01, actor_learning_rate=1e-4, critic_learning_rate=3e-4,
    conservative_weight=0.3, num_sampled_actions=10, lagrange=False)
"""Our OHIO CQL (``ohio_cql="ours"``, the one the ``quick`` and ``reduced`` records were
made with; E2E (shares) CQL's too): a tanh-Gaussian on ``[-1, 1]`` (shares as ``2 s - 1``),
min-Q weight 0.3, reward scale 0.01, and ``CQLConfig``'s entropy temperature (tuned from
1), backup (no entropy term) and (no) gradient clipping."""
E2E_SAC_OVERRIDES: dict[str, Any] = dict(
    head="softplus_scale_gaussian", discount=0.99, reward_scale=0.1,
    actor_learning_rate=1e-4, critic_learning_rate=4e-3, temperature=0.3,
    autotune_temperature=False, target_update_rate=0.005, grad_clip_norm=500.0,
    actor_grad_clip_norm=10.0, warmup_actions="policy", replay_actions="env")
"""``ohio_opt.rl`` SAC settings of the research code's online E2E SAC (its
``sac_e2e.py`` / ``main_SAC_e2e.py``): softplus mean and softplus scale, discount 0.99,
reward scale 0.1, learning rates 1e-4 (actor) / 4e-3 (critics), fixed temperature 0.3,
polyak 0.995, gradient norms clipped at 500 (critics) and 10 (actor), the policy
itself (sampled) acting from the first step (no uniform warm-up), and the replay keeping
the counts as decoded, ``max(0, int(a))`` per pair (:class:`ReportedCounts`)."""
E2E_SAC_WARMUP_STEPS = 120
"""Env steps before the research code's E2E SAC starts learning: its first update comes
in the seventh 20-step episode."""
E2E_ACTION_UNIT: dict[str, float] = {"CQL": 10.0}
"""Vehicles per unit of the research E2E learner's action where it is not one: its CQL
trains on the counts times 0.1 and deploys ten times its actions."""
E2E_KEEPS_IDLE_ROWS = frozenset({"CQL"})
"""The research E2E learners that keep the dataset's all-zero rows (its CQL loads every
transition; its BC and IQL drop the rows whose action is all zero)."""


_OPTIONAL_COUNTS = ("iql_steps", "cql_steps", "graph_width")


@dataclass(frozen=True)
class AgentSettings:
    """Training settings shared by the agents of one table.

    Defaults follow the research code (IQL: discount 0.97, temperature 3, expectile
    0.9, batch 100, reward scale 0.01, learning rates 1e-4 / 3e-4; OHIO CQL:
    :data:`OHIO_CQL_OVERRIDES`) except the update count (the paper: 200k). ``ohio_cql``
    picks the OHIO CQL (:data:`OHIO_CQLS`: ``"research"``, or ``"ours"``,
    :data:`OURS_OHIO_CQL_OVERRIDES`). ``device`` is every learner's torch device (an
    ``InputError`` for ``"cuda"`` without a GPU).
    """

    # Gradient updates per agent; IQL and CQL use their own counts where given.
    steps: int = 2000
    iql_steps: int | None = None
    cql_steps: int | None = None
    # Width of the two MLP layers (the paper: 256) and of the E2E edge layer.
    hidden: int = 256
    # Width of the GCN layer's output; N_FEATURES keeps the residual (the research code's
    # GCNConv(13, 13) + input); None uses ``hidden`` (no residual: the widths differ).
    graph_width: int | None = N_FEATURES
    # BC's learning rate (OHIO and E2E (shares); the research code's E2E uses
    # E2E_BC_LEARNING_RATE on its cosine schedule).
    bc_learning_rate: float = 1e-3
    # Transitions per update.
    batch_size: int = 100
    # SAC's fixed entropy temperature (the paper's default 0.3).
    sac_temperature: float = 0.3
    # Torch device of every learner ("cuda" for a GPU).
    device: str = "cpu"
    # The OHIO CQL: "research" (OHIO_CQL_OVERRIDES) or "ours" (OURS_OHIO_CQL_OVERRIDES).
    ohio_cql: str = "research"

    def __post_init__(self) -> None:
        for name in ("steps", "hidden", "batch_size"):
            positive_int(getattr(self, name), name)
        for name in _OPTIONAL_COUNTS:
            if getattr(self, name) is not None:
                positive_int(getattr(self, name), name, hint=" (or None)")
        check_device(self.device)
        if self.ohio_cql not in OHIO_CQLS:
            raise InputError(f"ohio_cql must be one of {', '.join(OHIO_CQLS)}; got "
                             f"{self.ohio_cql!r}.")
        for name in ("bc_learning_rate", "sac_temperature"):
            real(getattr(self, name), name, minimum=0.0, what="a finite number")

    def steps_for(self, algo: str) -> int:
        """Updates for ``algo`` (``"BC"``, ``"IQL"``, ``"CQL"``)."""
        own = {"IQL": self.iql_steps, "CQL": self.cql_steps}.get(algo)
        return self.steps if own is None else own


# --------------------------------------------------------------------------- actions


def edge_shares(idle: Any, flows: Any, origins: Any) -> np.ndarray:
    """Shares ``f_ij / q_i`` of the origin's idle vehicles, ``(N, E)`` (0 where ``q_i = 0``)."""
    q = np.atleast_2d(np.asarray(idle, dtype=float))
    f = np.atleast_2d(np.asarray(flows, dtype=float))
    o = np.asarray(origins, dtype=np.int64)
    qo = q[:, o]
    return np.divide(f, qo, out=np.zeros_like(f), where=qo > 0).clip(0.0, 1.0)


def shares_to_flows(shares: Any, idle: Any, origins: Any) -> np.ndarray:
    """Integer flows ``floor(p_ij q_i)`` with each station's shares capped to sum to one.

    ``shares`` ``(E,)`` in ``[0, 1]`` (clipped), ``idle`` ``(n,)``; the outflow of every
    station is at most its idle vehicles.
    """
    p = np.clip(np.asarray(shares, dtype=float).reshape(-1), 0.0, 1.0)
    q = np.asarray(idle, dtype=float).reshape(-1)
    o = np.asarray(origins, dtype=np.int64)
    total = np.bincount(o, weights=p, minlength=q.size)
    p = p / np.maximum(total, 1.0)[o]
    return np.floor(p * q[o] + 1e-9)


def count_edges(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Origins and destinations of the ``n^2`` ordered station pairs, self-loops included,
    in the research simulator's edge-list order.

    That simulator lists, station by station, the self-loop and then the out-edges of the
    complete digraph in increasing destination, and then keeps the distinct pairs in the
    iteration order of a Python set of those tuples: not row-major. The order decides which
    moves its first-come cap cuts. It is reproduced by building the same set (the hash of
    a tuple of ints does not depend on the interpreter's hash seed; it is the one of Python
    3.8 and later).
    """
    positive_int(n, "n")
    listed: list[tuple[int, int]] = []
    for i in range(int(n)):
        listed.append((i, i))
        listed.extend((i, j) for j in range(int(n)) if j != i)
    pairs = np.array(list(set(listed)), dtype=np.int64).reshape(-1, 2)
    return pairs[:, 0].copy(), pairs[:, 1].copy()


def _row_major(origins: np.ndarray, destinations: np.ndarray, n: int) -> np.ndarray:
    """Index of each off-diagonal pair among the env's ``n(n-1)`` row-major edges."""
    return origins * (n - 1) + destinations - (destinations > origins)


def counts_to_flows(counts: Any, idle: Any, origins: Any, destinations: Any) -> np.ndarray:
    """The research simulator's reading of per-pair vehicle counts, as env flows.

    ``counts`` ``(n^2,)`` over the pairs ``(origins, destinations)`` (in the order they are
    listed); ``idle`` ``(n,)``. Each count becomes ``max(0, int(a))`` (truncation toward
    zero); then, pair by pair in the listed order, self-loops skipped, the move is cut to
    the vehicles its origin still has idle (first come, first served). Returns the env's
    ``(n(n-1),)`` row-major flows.
    """
    a = np.asarray(counts, dtype=float).reshape(-1)
    o = np.asarray(origins, dtype=np.int64).reshape(-1)
    d = np.asarray(destinations, dtype=np.int64).reshape(-1)
    q = np.asarray(idle, dtype=float).reshape(-1)
    n = q.size
    if a.shape != o.shape or o.shape != d.shape or o.size != n * n:
        raise InputError(f"counts_to_flows needs one count per pair of the {n} stations "
                         f"({n * n}), got {a.size} counts for {o.size} pairs.")
    if not np.all(np.isfinite(a)):
        raise InputError("the counts contain non-finite values.")
    c = np.maximum(0.0, np.trunc(a))
    c[o == d] = 0.0
    # First come per origin: a pair gets what is left after the pairs listed before it.
    order = np.argsort(o, kind="stable")
    co, oo_ = c[order], o[order]
    csum = np.cumsum(co)
    start = np.searchsorted(oo_, np.arange(n))
    base = np.concatenate([[0.0], csum])[start][oo_]
    before = csum - co - base
    applied = np.empty_like(c)
    applied[order] = np.clip(q[oo_] - before, 0.0, co)
    flows = np.zeros(n * (n - 1))
    off = o != d
    flows[_row_major(o[off], d[off], n)] = applied[off]
    return flows


def research_rewards(traj: Any) -> np.ndarray:
    """The research code's transition reward: the next step's matching profit minus this
    step's rebalancing cost, from the dataset's ``next_matching_reward`` and
    ``rebalancing_cost`` fields.

    Its dataset script stores, at step ``t + 1``, the transition of step ``t`` with reward
    ``paxreward + rebreward``: ``paxreward`` the matching profit of step ``t + 1``
    (``pax_step``, floored at 0) and ``rebreward`` what ``reb_step`` returned at step
    ``t``, which is minus the rebalancing cost (the reward starts at 0 and each move
    subtracts its time times ``beta``). So the "``pax(t+1) + reb(t)``" of that code is
    ``pax(t+1) - cost(t)`` with the cost positive, the same quantity as here; the env's
    own step reward is ``pax(t) - cost(t)``.
    """
    for name in ("next_matching_reward", "rebalancing_cost"):
        if name not in traj:
            raise InputError(f"the dataset has no {name!r} field: collect it again with "
                             "collect() to read the research code's reward.")
    return (np.asarray(traj["next_matching_reward"], dtype=float)
            - np.asarray(traj["rebalancing_cost"], dtype=float))


def _transitions(obs: np.ndarray, next_obs: np.ndarray, actions: np.ndarray, traj: Any,
                 rewards: np.ndarray | None = None) -> dict[str, np.ndarray]:
    return {
        "observations": obs,
        "next_observations": next_obs,
        "actions": actions,
        "rewards": (np.asarray(traj["rewards"], dtype=float) if rewards is None
                    else np.asarray(rewards, dtype=float)),
        "terminals": np.asarray(traj["terminals"], dtype=bool),
        "timeouts": np.asarray(traj["timeouts"], dtype=bool),
    }


def _support(support: Any) -> ActionSupport:
    out = support if isinstance(support, ActionSupport) else support_of(support, None)
    if out is None:
        raise InputError("pass the learner (or its action_support) the dataset is built for.")
    return out


def _rewards(traj: Any, reward: str) -> np.ndarray | None:
    if reward not in REWARDS:
        raise InputError(f"reward must be one of {REWARDS}, got {reward!r}.")
    return None if reward == "step" else research_rewards(traj)


def ohio_dataset(high: oo.HighLevelDataset, n: int, support: Any = None,
                 reward: str = "step") -> dict[str, np.ndarray]:
    """OHIO transitions: the ``(N, n, 13)`` node features and the goal shares.

    The goal shares ``s`` are encoded in the learner's ``action_support`` (``support``:
    the learner or its support; default the simplex): as they are for a Dirichlet,
    ``2 s - 1`` for a tanh head. ``reward``: ``"step"`` (default, the env's step profit,
    every row) or ``"research"`` (the research code's ``pax(t+1) - reb(t)``, which its OHIO
    datasets also use; ``relabel_dataset`` carries the two fields it needs), with each
    episode's last step dropped as :func:`e2e_dataset` does (its ``pax(t+1)`` would be a
    matching past the episode's end).
    """
    sup = ActionSupport("simplex") if support is None else _support(support)
    actions = sup.encode(goal_fractions(high), 0.0, 1.0)
    out = _transitions(node_features(high["observations"], n),
                       node_features(high["next_observations"], n), actions, high,
                       _rewards(high, reward))
    if reward == "research":
        keep = ~high.episode_ends
        out = {k: v[keep] for k, v in out.items()}
    return out


def e2e_dataset(traj: oo.Trajectories, scenario: Scenario, support: Any = None,
                reward: str = "research", drop_idle_rows: bool = True,
                drop_last_steps: bool = True, action_unit: float = 1.0
                ) -> dict[str, np.ndarray]:
    """The research code's E2E transitions: node features and per-pair vehicle counts.

    Actions ``(N, n^2)`` over :func:`count_edges`' pairs: the applied flows off the
    diagonal and, on the self-loops, the vehicles INF and DTV assigned to their own
    station (the dataset's ``stays``; zeros for PROP and DISP, whose LP only moves).
    ``support`` is accepted for symmetry with the other builders and must be the
    ``"real"`` support of a softplus-Gaussian learner (counts are stored as they are).
    ``reward``: ``"research"`` (default, :func:`research_rewards`: ``pax(t+1) - reb(t)``)
    or ``"step"`` (``pax(t) - reb(t)``). ``drop_last_steps``: drop each episode's last
    step (whether it ends by a timeout or a terminal), as the research code's collection
    stores a transition only once the next step's matching has run inside the episode (19
    per 20-step episode); its ``pax(t+1)`` would be a matching past the episode's end.
    ``drop_idle_rows``: drop the transitions whose action is all zero, as the research
    code's E2E BC / IQL do when they load a dataset (its CQL keeps them).
    ``action_unit``: vehicles per unit of the stored action (the counts are divided by it;
    10 for the research code's CQL, :data:`E2E_ACTION_UNIT`).
    """
    if not (math.isfinite(action_unit) and action_unit > 0):
        raise InputError(f"action_unit must be a positive number, got {action_unit!r}.")
    if support is not None and _support(support).kind != "real":
        raise InputError("e2e_dataset holds vehicle counts for a learner with the 'real' "
                         "support (make_learner('E2E', ...)); for a shares learner use "
                         "shares_dataset.")
    n = scenario.n_regions
    o, d = count_edges(n)
    flows = np.atleast_2d(np.asarray(traj.actions, dtype=float))
    counts = np.zeros((flows.shape[0], n * n))
    off = o != d
    counts[:, off] = flows[:, _row_major(o[off], d[off], n)]
    if "stays" in traj:
        counts[:, ~off] = np.asarray(traj["stays"], dtype=float)[:, o[~off]]
    out = _transitions(node_features(traj.observations, n),
                       node_features(traj.next_observations, n), counts / action_unit, traj,
                       _rewards(traj, reward))
    keep = np.ones(len(counts), dtype=bool)
    if drop_last_steps:
        keep &= ~traj.episode_ends
    if drop_idle_rows:
        keep &= np.any(counts != 0, axis=1)
    return {k: v[keep] for k, v in out.items()}


def shares_dataset(traj: oo.Trajectories, scenario: Scenario, support: Any = None
                   ) -> dict[str, np.ndarray]:
    """E2E (shares) transitions: the ``(N, n, 13)`` node features and the per-edge shares.

    Actions are the shares of the origin's idle fleet sent along each edge, encoded in
    the learner's ``action_support`` (``support``; default ``[-1, 1]``: ``2 p - 1``);
    every row kept, the step's profit as reward.
    """
    n = scenario.n_regions
    origins, _ = scenario.edges
    shares = edge_shares(traj["idle"], traj.actions, origins)
    sup = ActionSupport("interval") if support is None else _support(support)
    return _transitions(node_features(traj.observations, n),
                        node_features(traj.next_observations, n),
                        sup.encode(shares, 0.0, 1.0), traj)


def family_dataset(kind: str, traj: oo.Trajectories, high: oo.HighLevelDataset | None,
                   scenario: Scenario, learner: Any, ohio_reward: str = "step"
                   ) -> dict[str, np.ndarray]:
    """The transitions ``kind``'s learner trains on (:func:`ohio_dataset` on the
    relabelled ``high`` with ``ohio_reward``, :func:`e2e_dataset` or
    :func:`shares_dataset` on ``traj``)."""
    if kind == "OHIO":
        if high is None:
            raise InputError("OHIO trains on the relabelled dataset: pass high.")
        return ohio_dataset(high, scenario.n_regions, learner, reward=ohio_reward)
    if kind == "E2E":
        algo = _algorithm_of(learner)
        return e2e_dataset(traj, scenario, learner, drop_idle_rows=algo not in E2E_KEEPS_IDLE_ROWS,
                           action_unit=E2E_ACTION_UNIT.get(algo, 1.0))
    if kind == "E2E (shares)":
        return shares_dataset(traj, scenario, learner)
    raise InputError(f"unknown agent kind {kind!r}; choose from {', '.join(KINDS)}.")


# --------------------------------------------------------------------------- learners


def _algorithm_of(learner: Any) -> str:
    """The :data:`ohio_opt.rl.ALGORITHMS` name of ``learner``'s class ("" if none)."""
    return next((name for name, cls in ALGORITHMS.items() if type(learner) is cls), "")


def e2e_action_unit(learner: Any) -> float:
    """Vehicles per unit of a research E2E ``learner``'s action (:data:`E2E_ACTION_UNIT`:
    10 for CQL, else 1)."""
    return E2E_ACTION_UNIT.get(_algorithm_of(learner), 1.0)


def e2e_random_actions(scenario: Scenario) -> dict[str, float]:
    """The research E2E CQL's uniform proposal for ``scenario``: each pair's count drawn
    on ``[0, V]`` with ``V`` the city's fleet divided by 10 (in the learner's units of 10
    vehicles: 0 to the whole fleet), and given the log-density ``V log(1/2)`` (that
    code's constant, not the box's ``-n^2 log V``)."""
    units = float(np.sum(scenario.fleet)) / 10.0
    return dict(random_action_low=0.0, random_action_high=units,
                random_log_density=units * math.log(0.5))



def make_learner(kind: str, algo: str, scenario: Scenario, seed: int,
                 settings: AgentSettings | None = None) -> Any:
    """An untrained ``ohio_opt.rl`` algorithm for ``kind``.

    Parameters
    ----------
    kind : {"OHIO", "E2E", "E2E (shares)"}
        ``"E2E"`` is the research code's end-to-end baseline (per-pair counts, raw
        inputs; BC and IQL a softplus-Gaussian head, BC by likelihood at 1e-4 on a
        cosine schedule; CQL a softplus mean and scale with :data:`E2E_CQL_OVERRIDES`);
        ``"E2E (shares)"`` ours (see the module docstring). OHIO's CQL is
        ``settings.ohio_cql``'s: the research code's (:data:`OHIO_CQL_OVERRIDES`, a
        Dirichlet over stations) by default, or ours (:data:`OURS_OHIO_CQL_OVERRIDES`).
    algo : {"BC", "IQL", "CQL"}
        ``ALGOS_OF[kind]`` lists those built for the family.
    scenario : Scenario
        Gives the stations, the GCN's graph and the edges.
    seed : int
        Seed of initialisation and batch sampling.
    settings : AgentSettings, optional
    """
    s = settings or AgentSettings()
    if kind not in KINDS:
        raise InputError(f"unknown agent kind {kind!r}; choose from {', '.join(KINDS)}.")
    if algo in ALGORITHMS and ALGORITHMS[algo].trains_online:
        raise InputError(f"{algo} is trained online, not on a dataset; build it with "
                         "make_sac and train it with train_sac.")
    if algo not in ALGOS:
        raise InputError(f"unknown algorithm {algo!r}; choose from {', '.join(ALGOS)}.")
    if algo not in ALGOS_OF[kind]:
        raise InputError(f"{kind} {algo} is not built; {kind} has "
                         f"{', '.join(ALGOS_OF[kind])}.")
    n = scenario.n_regions
    obs_shape = (n, N_FEATURES)
    graph = Graph(scenario.adjacency)
    if kind == "E2E":
        return _research_e2e(algo, scenario, seed, s)
    act_shape = (n,) if kind == "OHIO" else (int(scenario.edges[0].size),)
    common: dict[str, Any] = dict(batch_size=s.batch_size, seed=seed, network=_network(s),
                                  observation_statistics="feature", device=s.device)
    td: dict[str, Any] = dict(discount=0.97, reward_scale=0.01, actor_learning_rate=1e-4,
                              critic_learning_rate=3e-4)
    head = "dirichlet" if kind == "OHIO" else "gaussian"
    overrides: dict[str, dict[str, Any]] = {
        "BC": dict(head=head, loss="mse", learning_rate=s.bc_learning_rate),
        "IQL": dict(**td, head=head, temperature=3.0, expectile=0.9),
        "CQL": (dict(OHIO_CQL_OVERRIDES) if kind == "OHIO" and s.ohio_cql == "research"
                else dict(OURS_OHIO_CQL_OVERRIDES)),
    }
    edges = None if kind == "OHIO" else scenario.edges
    return build_learner(algo, obs_shape, act_shape, graph=graph, action_edges=edges,
                         **common, **overrides[algo])


def _research_network(s: AgentSettings) -> NetworkConfig:
    # A ReLU graph convolution (plus its input), then leaky-ReLU layers on [h_i, h_j].
    return replace(_network(s), activation="leaky_relu", graph_activation="relu")


def _research_e2e(algo: str, scenario: Scenario, seed: int, s: AgentSettings) -> Any:
    """The research code's E2E BC / IQL / CQL (see the module docstring)."""
    n = scenario.n_regions
    common: dict[str, Any] = dict(batch_size=s.batch_size, seed=seed,
                                  network=_research_network(s),
                                  normalize_observations=False, device=s.device)
    overrides: dict[str, dict[str, Any]] = {
        "BC": dict(head="softplus_gaussian", loss="nll", learning_rate=E2E_BC_LEARNING_RATE,
                   cosine_period=E2E_BC_COSINE_PERIOD),
        "IQL": dict(head="softplus_gaussian", temperature=3.0, expectile=0.9, discount=0.97,
                    reward_scale=0.01, actor_learning_rate=1e-4, critic_learning_rate=3e-4),
        "CQL": dict(**E2E_CQL_OVERRIDES, **e2e_random_actions(scenario)),
    }
    return build_learner(algo, (n, N_FEATURES), (n * n,), graph=Graph(scenario.adjacency),
                         action_edges=count_edges(n), **common, **overrides[algo])


def _network(s: AgentSettings) -> NetworkConfig:
    return NetworkConfig(encoder="gcn", hidden_dims=(s.hidden, s.hidden),
                         graph_hidden_dim=s.graph_width or s.hidden, graph_layers=1)


def make_sac(scenario: Scenario, seed: int, schedule: FineTuneSchedule | None = None,
             settings: AgentSettings | None = None, kind: str = "OHIO",
             warmup_steps: int = SAC_WARMUP_STEPS, head: str = "tanh_gaussian") -> SAC:
    """A SAC learner (tanh-Gaussian on ``[-1, 1]`` unless ``head`` says otherwise) for
    ``kind``'s actions.

    Discount 0.97, reward scale 0.01, fixed temperature ``settings.sac_temperature``
    (default 0.3, the paper's), one update per env step; the learning rates are
    ``SACConfig``'s (3e-4).

    Parameters
    ----------
    scenario : Scenario
        Gives the stations, the GCN's graph and the edges.
    seed : int
        Seed of initialisation, warm-up actions and batch sampling.
    schedule : FineTuneSchedule, optional
        Used when ``train_online`` gets an offline dataset (fine-tuning); default
        ``FineTuneSchedule()``.
    settings : AgentSettings, optional
        Widths and batch size.
    kind : {"OHIO", "E2E (shares)", "E2E"}
        ``"OHIO"``: goal shares ``2 s - 1``, ``(n,)``; ``"E2E (shares)"``: edge shares
        ``2 p - 1``, ``(E,)``, with the edge-wise actor (see :func:`make_env`); ``"E2E"``:
        the research code's E2E SAC, per-pair counts ``(n^2,)`` from a softplus mean and
        scale on the research E2E actor, raw inputs, :data:`E2E_SAC_OVERRIDES` (its
        discount, reward scale, learning rates, temperature 0.3 and clips replace the
        ones above and ``settings.sac_temperature``; the policy acts from the first
        step).
    warmup_steps : int
        Env steps before learning, when trained from scratch (of uniform random actions,
        but for ``"E2E"``, whose policy acts).
    head : str
        The policy head of ``"OHIO"`` and ``"E2E (shares)"`` (``ohio_opt.rl``'s; default
        ``"tanh_gaussian"``): ``"dirichlet"`` for an OHIO SAC fine-tuned from the research
        OHIO CQL (``SAC.initialize_from`` needs the same head). ``"E2E"`` keeps its own.
    """
    s = settings or AgentSettings()
    if kind not in KINDS:
        raise InputError(f"unknown agent kind {kind!r}; choose from {', '.join(KINDS)}.")
    if kind == "E2E" and head != "tanh_gaussian":
        raise InputError("the research E2E SAC keeps its softplus-scale head; head applies "
                         "to 'OHIO' and 'E2E (shares)'.")
    positive_int(warmup_steps, "warmup_steps")
    n = scenario.n_regions
    if kind == "E2E":
        return build_learner(  # type: ignore[return-value]
            "SAC", (n, N_FEATURES), (n * n,), graph=Graph(scenario.adjacency),
            action_edges=count_edges(n), batch_size=s.batch_size, seed=seed,
            network=_research_network(s), normalize_observations=False, device=s.device,
            schedule=schedule or FineTuneSchedule(), warmup_steps=warmup_steps,
            **E2E_SAC_OVERRIDES)
    act_shape = (n,) if kind == "OHIO" else (int(scenario.edges[0].size),)
    edges = None if kind == "OHIO" else scenario.edges
    return build_learner(  # type: ignore[return-value]
        "SAC", (n, N_FEATURES), act_shape, graph=Graph(scenario.adjacency),
        action_edges=edges, discount=0.97, reward_scale=0.01, batch_size=s.batch_size,
        seed=seed, temperature=s.sac_temperature, network=_network(s), head=head,
        observation_statistics="feature", device=s.device,
        schedule=schedule or FineTuneSchedule(), warmup_steps=warmup_steps)


def train_sac(kind: str, scenario: Scenario, observations: Any, episodes: int, seed: int,
              settings: AgentSettings | None = None,
              warmup_steps: int = SAC_WARMUP_STEPS, num_envs: int = 1,
              validate: Any = None, validate_every: int | None = None
              ) -> tuple[SAC, np.ndarray]:
    """Train a ``kind`` SAC agent online from scratch on ``scenario``'s city.

    Parameters
    ----------
    kind : {"OHIO", "E2E (shares)", "E2E"}
    scenario : Scenario
    observations : array_like, (N, n, 13)
        Node features (``node_features`` of some episodes of the city) on which the
        agent's observation statistics are fitted before it starts.
    episodes : int
        Online episodes (each ``env.episode_steps`` steps).
    seed : int
        Seed of the learner; the first env reset gets ``seed * SEED_STRIDE + 1`` (later
        resets continue its stream), not a seed of the examples' evaluation episodes.
    settings : AgentSettings, optional
        Widths and batch size; the batch is capped at ``warmup_steps`` so that learning
        starts right after the warm-up.
    warmup_steps : int
        Env steps of uniform random actions before the first update.
    num_envs : int
        Episodes run side by side (:func:`make_vector_env`; ``episodes`` a multiple of
        it), one update per transition as with one: 1 (default) runs :func:`make_env`.
    validate, validate_every
        ``validate(learner) -> float`` scored every ``validate_every`` episodes
        (``SAC.train_online``; the curve in ``learner.validation_curve``); None: not scored.

    Returns
    -------
    learner : SAC
    returns : ndarray
        The profit of each training episode (stochastic policy, warm-up included).
    """
    positive_int(episodes, "episodes")
    positive_int(warmup_steps, "warmup_steps")
    s = settings or AgentSettings()
    s = replace(s, batch_size=min(s.batch_size, warmup_steps))
    sac = make_sac(scenario, seed, settings=s, kind=kind, warmup_steps=warmup_steps)
    returns = train_from_scratch(
        sac, lambda: make_env(kind, scenario, sac), episodes, seed=seed * SEED_STRIDE + 1,
        observations=observations, num_envs=num_envs, validate=validate,
        validate_every=validate_every)
    return sac, np.asarray(returns, dtype=float)


class EdgeFlows:
    """The E2E low-level map: edge shares ``(E,)`` of the origins' idle vehicles to integer
    flows (:func:`shares_to_flows`), called as ``(idle, shares)`` like a controller."""

    def __init__(self, origins: Any) -> None:
        self.origins = np.asarray(origins, dtype=np.int64)

    def __call__(self, state: Any, shares: Any) -> np.ndarray:
        return shares_to_flows(shares, state, self.origins)


class EdgeCounts:
    """The research code's E2E low-level map: per-pair vehicle counts ``(n^2,)`` (in
    :func:`count_edges`' order) to env flows by :func:`counts_to_flows`, called as
    ``(idle, counts)`` like a controller. ``unit``: vehicles per unit of the counts given
    (multiplied before :func:`counts_to_flows`' truncation; 10 for the research E2E CQL)."""

    def __init__(self, n: int, unit: float = 1.0) -> None:
        if not (math.isfinite(unit) and unit > 0):
            raise InputError(f"unit must be a positive number, got {unit!r}.")
        self.origins, self.destinations = count_edges(n)
        self.unit = float(unit)

    def __call__(self, state: Any, counts: Any) -> np.ndarray:
        a = np.asarray(counts, dtype=float)
        return counts_to_flows(a * self.unit if self.unit != 1.0 else a, state,
                               self.origins, self.destinations)


class ReportedCounts(gym.Wrapper):
    """Reports each step's per-pair counts as the research code decodes (and stores) them,
    ``max(0, int(a))`` before the first-come cap, in ``info["replay_action"]`` (SAC's
    ``replay_actions="env"`` keeps them in its replay)."""

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["replay_action"] = np.maximum(0.0, np.trunc(np.asarray(action, dtype=float)))
        return obs, reward, terminated, truncated, info


def _low_level(kind: str, env: VehicleRoutingEnv, unit: float = 1.0) -> tuple[Any, int]:
    """The low-level policy of ``kind`` and the width of its goal."""
    if kind == "OHIO":
        return GoalController(env.n, env.edge_reb_steps), env.n
    if kind == "E2E (shares)":
        return EdgeFlows(env.origins), env.n_edges
    if kind == "E2E":
        return EdgeCounts(env.n, unit), env.n * env.n
    raise InputError(f"unknown agent kind {kind!r}; choose from {', '.join(KINDS)}.")


def make_agent(kind: str, learner: Any, env: VehicleRoutingEnv) -> HierarchicalAgent:
    """The deployable agent: ``HierarchicalAgent`` (horizon 1) over the LP (OHIO), over
    :class:`EdgeFlows` (E2E (shares)) or over :class:`EdgeCounts` (E2E).

    OHIO and E2E (shares): the learner's deterministic outputs are decoded by its
    ``action_support`` to shares in ``[0, 1]`` (goal shares per station, or edge shares),
    which the low-level map turns into flows from the idle vehicles in the observation.
    E2E: the policy is sampled (as the research code's test does) and the counts go to
    :class:`EdgeCounts` in the learner's unit (:func:`e2e_action_unit`: ten vehicles for
    CQL); :func:`agent_returns` seeds the sampling.
    """
    low_level, width = _low_level(kind, env,
                                  e2e_action_unit(learner) if kind == "E2E" else 1.0)
    if kind == "E2E":
        return HierarchicalAgent(learner, low_level, 1, state_fn=controller_state,
                                 deterministic=False)
    return HierarchicalAgent(learner, low_level, 1, state_fn=controller_state,
                             goal_low=np.zeros(width), goal_high=np.ones(width))


def make_env(kind: str, city: str | Scenario, learner: Any) -> gym.Env:
    """The simulator as ``learner`` acts in it online: its outputs (in its
    ``action_support``) decoded to shares and applied by ``kind``'s low-level map, the
    path of :func:`make_agent`. ``"E2E"``: the sampled per-pair counts as they are
    (``[0, inf)``: a negative count is none) through :class:`EdgeCounts`, under
    :class:`ReportedCounts`."""
    env = VehicleRoutingEnv(city)
    low_level, width = _low_level(kind, env)
    high = np.full(width, np.inf) if kind == "E2E" else np.ones(width)
    goal_env = GoalConditionedEnv(env, low_level, np.zeros(width), high,
                                  state_fn=controller_state)
    out = SupportActionEnv(goal_env, learner)
    return ReportedCounts(out) if kind == "E2E" else out


def make_vector_env(kind: str, city: str | Scenario, learner: Any, num_envs: int
                    ) -> gym.vector.SyncVectorEnv:
    """``num_envs`` copies of :func:`make_env`'s environment stepped side by side
    (``ohio_opt.rl.vector_env``, gymnasium's ``SyncVectorEnv``) for ``SAC.train_online``:
    one forward pass acts for all of them. Synchronous: on 2 cores the updates, not the
    simulator, take the time, so worker processes would only compete with them."""
    scenario = city if isinstance(city, Scenario) else VehicleRoutingEnv(city).scenario
    return vector_env(lambda: make_env(kind, scenario, learner), num_envs)


def agent_returns(kind: str, learner: Any, city: str | Scenario, episodes: int, seed: int
                  ) -> np.ndarray:
    """Profits of the deployed agent on the episodes ``seed * SEED_STRIDE + i``.

    These are the episodes of ``evaluate_policy(city, ..., episodes, seed)``, so agents
    and behaviour policies meet the same requests; a sampled policy (E2E) draws from
    torch's generator seeded with ``seed`` (restored afterwards).
    """
    env = VehicleRoutingEnv(city)
    with seeded_torch(seed):
        result = evaluate(make_agent(kind, learner, env), lambda: env, episodes,
                          seed * SEED_STRIDE)
    return np.asarray(result.returns, dtype=float)


# --------------------------------------------------------------------------- diagnostics


def head_diagnostics(learner: Any, data: dict[str, np.ndarray], max_transitions: int = 2000,
                     seed: int = 0, goal_shares: bool = False) -> dict[str, float]:
    """How well the learner's action head explains the dataset's actions.

    On up to ``max_transitions`` transitions of ``data`` (drawn with ``seed``; the actions
    encoded in the learner's ``action_support``, as :func:`ohio_dataset`,
    :func:`e2e_dataset` and :func:`shares_dataset` give them):

    - ``log_prob``: mean log-probability of the dataset actions per transition, and
      ``log_prob_per_entry`` divided by the action's entries;
    - ``mode_abs_error``: mean absolute error between the deterministic action (the one
      deployed: the Dirichlet mean, the tanh mean) and the dataset action, in shares
      (in vehicles for the research code's E2E, whose actions are counts: times
      :func:`e2e_action_unit`);
      with ``goal_shares`` (OHIO goals, which :class:`GoalController` rescales to sum to
      one) both are first divided by their sum over stations;
    - Dirichlet heads: ``concentration_sum`` (mean over states of ``sum_i alpha_i``: the
      larger, the tighter around the mean), ``concentration_min`` / ``_max`` / ``_median``
      over all entries, ``below_one`` (share of ``alpha_i < 1``: mass piled on the
      simplex's faces) and ``at_floor`` (share within 1e-2 of the numerical floor);
    - Gaussian heads: ``std_mean`` / ``std_min`` of the (state-independent) scale;
      tanh- and softplus-Gaussian heads: the same of the state-dependent scale over the
      states.
    """
    n = len(data["actions"])
    idx = np.random.default_rng(seed).permutation(n)[: max(1, int(max_transitions))]
    target = np.asarray(data["actions"], dtype=np.float64)[idx]
    out, mode = head_statistics(learner, np.asarray(data["observations"])[idx], target)
    support = learner.action_support
    mode, target = support.decode(mode, 0.0, 1.0), support.decode(target, 0.0, 1.0)
    if support.kind == "real":  # per-pair counts, in vehicles (CQL's are in tens)
        unit = e2e_action_unit(learner)
        mode, target = mode * unit, target * unit
    if goal_shares:
        mode, target = (np.clip(x, 0.0, None) for x in (mode, target))
        mode, target = (x / np.maximum(x.sum(-1, keepdims=True), 1e-12)
                        for x in (mode, target))
    out["mode_abs_error"] = float(np.mean(np.abs(mode - target)))
    return out


def fit_with_diagnostics(learner: Any, data: dict[str, np.ndarray], steps: int, every: int,
                         max_transitions: int = 2000, goal_shares: bool = False
                         ) -> list[dict[str, float]]:
    """Train ``learner`` for ``steps`` updates on ``data``, recording
    :func:`head_diagnostics` before the first update and every ``every`` updates.

    Each row holds ``updates`` and the diagnostics; the training is the one of
    ``learner.fit(data, steps)`` (the same batches, in ``every``-update chunks).
    """
    if steps < 1 or every < 1:
        raise InputError(f"steps and every must be positive integers, got {steps}, {every}.")
    if learner.total_updates == 0:
        learner.normalizer.fit(np.asarray(data["observations"]))
    def row(done: int) -> dict[str, float]:
        return {"updates": float(done),
                **head_diagnostics(learner, data, max_transitions, goal_shares=goal_shares)}

    rows = [row(0)]
    done = 0
    while done < steps:
        chunk = min(every, steps - done)
        learner.fit(data, chunk, progress=False)
        done += chunk
        rows.append(row(done))
    return rows
