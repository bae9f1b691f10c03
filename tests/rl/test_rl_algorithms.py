"""One shared tester run over BC, IQL, CQL and SAC (d3rlpy's algo_tester habit)."""

from __future__ import annotations

import csv
import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from rl_helpers import make_dataset

from ohio_opt.errors import DatasetError, InputError, OhioError
from ohio_opt.rl import (
    BC,
    CQL,
    IQL,
    SAC,
    BCConfig,
    CQLConfig,
    FineTuneSchedule,
    IQLConfig,
    NetworkConfig,
    SACConfig,
)
from ohio_opt.rl.pointmass import PointMassEnv

SMALL = NetworkConfig(hidden_dims=(16, 16))
OBS, ACT = (3,), (2,)

ALGORITHMS = {
    "BC": (BC, BCConfig),
    "IQL": (IQL, IQLConfig),
    "CQL": (CQL, CQLConfig),
    "SAC": (SAC, SACConfig),
}


def build(name: str, **overrides):
    cls, config_cls = ALGORITHMS[name]
    kwargs = {"network": SMALL, "batch_size": 16, "log_interval": 5, **overrides}
    return cls(config_cls(**kwargs), OBS, ACT)


def params(algo) -> dict[str, torch.Tensor]:
    out = {}
    for name in algo.module_names:
        for pname, p in getattr(algo, name).named_parameters():
            out[f"{name}.{pname}"] = p.detach().clone()
    return out


def probe_obs() -> np.ndarray:
    return np.random.default_rng(123).normal(size=(7, *OBS)).astype(np.float32)


@pytest.fixture(params=list(ALGORITHMS))
def name(request) -> str:
    return request.param


def test_act_shapes_and_determinism(name, dataset):
    algo = build(name)
    algo.fit(dataset, 3, progress=False)
    obs = probe_obs()
    batch = algo.act(obs)
    assert batch.shape == (7, *ACT)
    assert algo.act(obs[0]).shape == ACT
    np.testing.assert_array_equal(algo.act(obs), batch)
    stochastic = algo.act(obs, deterministic=False)
    assert stochastic.shape == (7, *ACT) and np.all(np.isfinite(stochastic))
    with pytest.raises(InputError, match="expected"):
        algo.act(np.zeros((4, 5)))


def test_update_metrics_finite_and_namespaced(name, dataset):
    algo = build(name)
    algo.normalizer.fit(dataset.observations)
    batch = {k: getattr(dataset, k)[:16] for k in
             ("observations", "actions", "rewards", "next_observations", "terminals")}
    for _ in range(3):
        metrics = algo.update(batch)
    assert metrics
    for key, value in metrics.items():
        assert "/" in key, key
        assert isinstance(value, float) and np.isfinite(value), (key, value)


def test_parameters_change_after_update(name, dataset):
    algo = build(name)
    before = params(algo)
    algo.fit(dataset, 2, progress=False)
    after = params(algo)
    frozen = {"temperature.log_value", "lagrange_multiplier.log_value"}
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    expected = {k for k in before if k not in frozen}
    assert expected <= changed, sorted(expected - changed)


def test_save_load_gives_identical_actions(name, dataset, tmp_path):
    algo = build(name)
    algo.fit(dataset, 5, progress=False)
    path = tmp_path / "algo.pt"
    algo.save(path)
    other = build(name, seed=99)
    assert not np.array_equal(other.act(probe_obs()), algo.act(probe_obs()))
    other.load(path)
    np.testing.assert_array_equal(other.act(probe_obs()), algo.act(probe_obs()))
    rebuilt = type(algo).from_checkpoint(path)
    np.testing.assert_array_equal(rebuilt.act(probe_obs()), algo.act(probe_obs()))
    assert rebuilt.config == algo.config
    # no temporary files are left beside the checkpoint
    assert [p.name for p in tmp_path.iterdir()] == ["algo.pt"]


def test_load_refuses_other_algorithm(name, dataset, tmp_path):
    algo = build(name)
    path = tmp_path / "algo.pt"
    algo.save(path)
    other_name = "IQL" if name != "IQL" else "BC"
    with pytest.raises(InputError, match="load it with that class"):
        build(other_name).load(path)


def test_interrupted_fit_resumes_to_the_same_result(name, dataset, tmp_path):
    full = build(name)
    full.fit(dataset, 10, progress=False)

    ckpt = tmp_path / "run.pt"
    first = build(name)
    first.fit(dataset, 6, checkpoint_path=ckpt, checkpoint_interval=3, progress=False)
    # A new process picks the run up: 6 updates done, 4 to go.
    resumed = build(name)
    resumed.fit(dataset, 10, checkpoint_path=ckpt, progress=False)
    assert resumed.total_updates == 10
    np.testing.assert_allclose(resumed.act(probe_obs()), full.act(probe_obs()), atol=1e-6)


def test_metrics_csv(name, dataset, tmp_path):
    algo = build(name)
    path = tmp_path / "metrics.csv"
    history = algo.fit(dataset, 10, metrics_path=path, progress=False)
    assert len(history) == 2  # log_interval 5
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["step"]) for r in rows] == [5.0, 10.0]
    assert set(history[0]) <= set(rows[0])


@pytest.mark.parametrize("critic_algo", ["IQL", "CQL", "SAC"])
def test_twin_critics_identical_architecture(critic_algo):
    algo = build(critic_algo)
    critic = algo.critic
    assert critic.ensemble_size == 2
    # Every parameter is stacked over members: same shapes by construction...
    for pname, p in critic.named_parameters():
        assert p.shape[0] == 2, pname
        # ...and the members are initialised independently.
        assert not torch.equal(p[0], p[1]), pname
    target = [(n, p.shape) for n, p in algo.critic_target.named_parameters()]
    assert target == [(n, p.shape) for n, p in critic.named_parameters()]


def test_dataset_validation(name):
    algo = build(name)
    bad = make_dataset(act_shape=(3,))
    with pytest.raises(DatasetError, match="per-transition shape"):
        algo.fit(bad, 1, progress=False)
    data = make_dataset()
    # The last field the algorithm reads is required (BC reads observations and actions
    # alone; the TD learners every transition field).
    from ohio_opt.rl.utils import TRANSITION_FIELDS

    needed = type(algo).batch_fields or TRANSITION_FIELDS
    as_dict = dataclasses.asdict(data)
    del as_dict[needed[-1]]
    with pytest.raises(DatasetError, match=needed[-1]):
        algo.fit(as_dict, 1, progress=False)
    field = "rewards" if "rewards" in needed else "actions"
    getattr(data, field)[3] = np.nan
    with pytest.raises(OhioError, match="NaN"):
        algo.fit(data, 1, progress=False)


def test_accepts_plain_dict(name, dataset):
    algo = build(name)
    algo.fit(dataclasses.asdict(dataset), 2, progress=False)
    assert algo.total_updates == 2


def test_iql_reads_its_value_target_where_the_config_says():
    # "next_state" (the research code's robosuite IQL): V and the advantages from
    # min Q̄(s', a) with the logged action; "state" (IQL): min Q̄(s, a).
    from ohio_opt.rl.iql import expectile_loss

    data = dataclasses.asdict(make_dataset(n=64))
    batch = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)) for k, v in data.items()
             if k in ("observations", "actions", "rewards", "next_observations",
                      "terminals")}
    for target in ("state", "next_state"):
        algo = IQL(IQLConfig(network=SMALL, seed=0, value_target=target), OBS, ACT)
        _, logs = algo._losses(batch)
        at = batch["observations" if target == "state" else "next_observations"]
        with torch.no_grad():
            q = algo.critic_target(at, batch["actions"]).min(0).values
            v = algo.value(batch["observations"])[0]
        expected = expectile_loss(q - v, algo.config.expectile)
        torch.testing.assert_close(logs["critic/value_loss"], expected)
    with pytest.raises(InputError, match="value_target must be one of"):
        IQLConfig(value_target="next")


def test_config_validation_messages():
    with pytest.raises(InputError, match="expectile"):
        IQLConfig(expectile=1.5)
    with pytest.raises(InputError, match="stochastic head"):
        BCConfig(loss="nll", head="deterministic")
    with pytest.raises(InputError, match="num_sampled_actions"):
        CQLConfig(num_sampled_actions=0)
    with pytest.raises(InputError, match="batch_size"):
        SACConfig(batch_size=0)
    with pytest.raises(InputError, match="needs a IQLConfig"):
        IQL(BCConfig(), OBS, ACT)


# -- every config field has an observable effect ----------------------------------------

# Alternative value per field (and a base under which it acts), where "change it" is not
# simply flipping a bool or doubling a number.
ALTERNATIVES = {
    "network": NetworkConfig(hidden_dims=(8, 8)),
    "cosine_period": 2,  # the rate falls to 0 at the second of the probe's 4 updates
    "grad_clip_norm": 1e-3,
    "actor_grad_clip_norm": 1e-3,
    "random_log_density": 5.0,
    "sample_layout": "tiled",
    "warmup_actions": "policy",
    "batch_size": 8,
    "log_interval": 2,
    "max_weight": 0.5,
    "expectile": 0.6,
    "discount": 0.5,
    "n_critics": 3,
    "target_update_rate": 0.5,
    "num_sampled_actions": 3,
    "target_action_gap": -5.0,
    "temperature": 0.05,
    "initial_temperature": 0.1,
    "schedule": FineTuneSchedule(critic_only_episodes=0, offline_ratio_start=1.0,
                                 offline_ratio_end=1.0),
    "warmup_steps": 0,
    "replay_capacity": 5,
    "online_batch_size": 8,
    "head": {"BC": "gaussian", "IQL": "tanh_gaussian", "SAC": "tanh_gaussian",
             "CQL": "softplus_gaussian"},
    "loss": "nll",
    "value_target": "next_state",
    "precision": "bfloat16",
}
BASES = {
    ("BC", "loss"): {"head": "gaussian"},
    ("BC", "head"): {"loss": "nll", "head": "tanh_gaussian"},
    ("CQL", "target_action_gap"): {"lagrange": True},
    ("CQL", "lagrange_learning_rate"): {"lagrange": True},
    ("SAC", "temperature_learning_rate"): {"autotune_temperature": True},
    ("SAC", "target_entropy"): {"autotune_temperature": True},
    ("SAC", "replay_capacity"): {"warmup_steps": 0},
    ("SAC", "head"): {"head": "gaussian"},
    ("SAC", "warmup_actions"): {"warmup_steps": 16},  # learns after the warm-up's actions
    # An unbounded head needs the uniform proposal's box; the box's ends act on their own.
    ("CQL", "head"): {"random_action_low": -1.0, "random_action_high": 1.0},
    ("CQL", "random_action_low"): {"random_action_low": -1.0, "random_action_high": 1.0},
    ("CQL", "random_action_high"): {"random_action_low": -1.0, "random_action_high": 1.0},
}
#: SAC fields that act only in train_online: from scratch, or fine-tuning from a dataset.
ONLINE_FIELDS = {"updates_per_step": "finetune", "warmup_steps": "scratch",
                 "replay_capacity": "scratch", "schedule": "finetune",
                 "warmup_actions": "scratch",
                 "online_batch_size": "finetune"}
#: Fields left out here: ``device`` has no second value on a CPU-only test machine;
#: ``compile`` changes speed, not values (test_compiled_losses_match_eager covers it);
#: ``observation_statistics`` acts only on observations with a node axis (the probe here is
#: flat; test_learner_with_feature_statistics_sees_pooled_inputs covers it).
#: ``replay_actions="env"`` needs an env that reports ``info["replay_action"]`` (the point
#: mass does not; test_rl_unbounded_actions covers it).
UNTESTABLE = {"device", "compile", "observation_statistics", "replay_actions"}


def _alternative(name: str, field: dataclasses.Field, base_value):
    alt = ALTERNATIVES.get(field.name)
    if isinstance(alt, dict):
        return alt[name]
    if alt is not None:
        return alt
    if field.name == "target_entropy":
        return 5.0
    if isinstance(base_value, bool):
        return not base_value
    if isinstance(base_value, int):
        return base_value + 1
    if isinstance(base_value, float):
        return base_value * 3.0 if base_value else 0.5
    raise AssertionError(f"no alternative for {name}.{field.name}")


def _observe(name: str, overrides: dict, online: str | None):
    torch.manual_seed(0)
    data = make_dataset(n=64)
    algo = build(name, **overrides)
    if online:
        env = PointMassEnv(horizon=8)
        algo = type(algo)(algo.config, (2,), (2,))
        offline = make_dataset(n=64, obs_shape=(2,))
        offline.observations = np.clip(offline.observations, -1, 1)
        algo.train_online(env, 3, offline_dataset=offline if online == "finetune" else None,
                          seed=0, progress=False)
        obs = probe_obs()[:, :2]
        history: list = []
    else:
        history = algo.fit(data, 4, progress=False)
        obs = probe_obs()
    acts = algo.act(obs)
    t_obs = torch.as_tensor(obs)
    values = [acts]
    if hasattr(algo, "critic"):
        with torch.no_grad():
            q = algo.critic(algo.normalizer(t_obs), torch.as_tensor(acts))
        values.append(q.numpy())
    if hasattr(algo, "value"):
        with torch.no_grad():
            values.append(algo.value(algo.normalizer(t_obs)).numpy())
    return values, len(history), {k: round(v, 6) for row in history for k, v in row.items()}


def _differs(a, b) -> bool:
    va, na, ma = a
    vb, nb, mb = b
    if na != nb or ma != mb:
        return True
    pairs = zip(va, vb, strict=True)
    return any(x.shape != y.shape or not np.allclose(x, y, atol=1e-7) for x, y in pairs)


CASES = [
    (algo, f.name)
    for algo, (_, config_cls) in ALGORITHMS.items()
    for f in dataclasses.fields(config_cls)
    if f.name not in UNTESTABLE
]


@pytest.mark.parametrize(("name", "field_name"), CASES, ids=[f"{a}.{f}" for a, f in CASES])
def test_every_config_field_has_an_effect(name, field_name):
    _, config_cls = ALGORITHMS[name]
    field = {f.name: f for f in dataclasses.fields(config_cls)}[field_name]
    base = dict(BASES.get((name, field_name), {}))
    base_config = config_cls(network=SMALL, batch_size=16, log_interval=5, **base)
    value = getattr(base_config, field_name)
    alt = _alternative(name, field, value)
    online = ONLINE_FIELDS.get(field_name) if name == "SAC" else None
    reference = _observe(name, base, online)
    changed = _observe(name, {**base, field_name: alt}, online)
    message = f"{name}.{field_name}: {value!r} -> {alt!r} changed nothing"
    assert _differs(reference, changed), message


@pytest.mark.parametrize(
    ("algo_name", "online"),
    [(a, None) for a in ALGORITHMS] + [("SAC", "scratch"), ("SAC", "finetune")],
)
def test_field_effect_check_is_deterministic(algo_name, online):
    # Without this, test_every_config_field_has_an_effect could pass on noise alone.
    assert not _differs(_observe(algo_name, {}, online), _observe(algo_name, {}, online))


COMPILE_CHECK = """
import numpy as np, torch
from ohio_opt.rl import BC, BCConfig, NetworkConfig
cfg = dict(network=NetworkConfig(hidden_dims=(16, 16)), batch_size=16)
eager, compiled = BC(BCConfig(**cfg), (3,), (2,)), BC(BCConfig(**cfg, compile=True), (3,), (2,))
assert compiled._loss_fn is not compiled._losses
rng = np.random.default_rng(0)
batch = {"observations": torch.randn(16, 3), "actions": torch.rand(16, 2) - 0.5}
loss_e, _ = eager._loss_fn(dict(batch))
loss_c, _ = compiled._loss_fn(dict(batch))
torch.testing.assert_close(loss_c, loss_e, rtol=1e-5, atol=1e-6)
print("same")
"""


def test_compiled_losses_match_eager():
    # In a subprocess: torch.compile leaves compile workers behind that would slow the
    # rest of the suite on two cores.
    env = dict(os.environ, TORCHINDUCTOR_COMPILE_THREADS="1")
    out = subprocess.run([sys.executable, "-c", COMPILE_CHECK], capture_output=True,
                         text=True, env=env, timeout=300, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "same", out.stderr[-2000:]


def test_normalizer_keeps_constant_features_of_order_one():
    from ohio_opt.rl.utils import ObservationNormalizer

    rng = np.random.default_rng(0)
    obs = np.stack([rng.normal(3.0, 2.0, 500), np.full(500, 15.0), np.zeros(500)], axis=1)
    norm = ObservationNormalizer((3,))
    norm.fit(obs)
    torch.testing.assert_close(norm.std, torch.tensor([obs[:, 0].std(ddof=1), 15.0, 1.0],
                                                      dtype=torch.float32))
    # A capacity that drops from 15 to 10 at deployment stays of order one.
    out = norm(torch.tensor([[3.0, 10.0, 1.0]]))
    assert torch.all(out.abs() <= 1.0)
    # Constant columns are scaled, not centred: 15 reads 1 on every training row (a weight
    # learns on it) and 10 at deployment reads 2/3; an all-zero column stays 0.
    torch.testing.assert_close(norm(torch.as_tensor(obs, dtype=torch.float32))[:, 1:],
                               torch.tensor([[1.0, 0.0]]).expand(500, 2))
    torch.testing.assert_close(out[0, 1], torch.tensor(10.0 / 15.0))


def test_normalizer_pools_node_features_and_checks_shapes():
    from ohio_opt.rl.utils import ObservationNormalizer

    rng = np.random.default_rng(1)
    # Node 0 never varies in feature 0: pooled statistics keep it of order one.
    obs = rng.normal([1.0, -2.0], [0.5, 3.0], (400, 4, 2))
    obs[:, 0, 0] = 7.0
    norm = ObservationNormalizer((4, 2), statistics="feature")
    norm.fit(obs)
    pooled = obs.reshape(-1, 2)
    assert norm.mean.shape == (2,)
    torch.testing.assert_close(norm.mean.double(), torch.as_tensor(pooled.mean(0)))
    torch.testing.assert_close(norm.std.double(), torch.as_tensor(pooled.std(0, ddof=1)),
                               rtol=1e-6, atol=1e-6)
    out = norm(torch.as_tensor(obs, dtype=torch.float32))
    assert out.shape == obs.shape and out.abs().max() < 10
    # The same statistics apply to a graph with more nodes.
    assert norm(torch.zeros(3, 9, 2)).shape == (3, 9, 2)
    with pytest.raises(DatasetError, match="built for"):
        norm.fit(obs[:, :3])
    with pytest.raises(InputError, match="observation statistics"):
        ObservationNormalizer((4, 2), statistics="node")
    with pytest.raises(InputError, match="observation_statistics"):
        BCConfig(observation_statistics="pooled")


def test_learner_with_feature_statistics_sees_pooled_inputs(tmp_path):
    data = make_dataset(n=64, obs_shape=(4, 3))
    data.observations[:, 0, 0] = 5.0  # one node never varies in feature 0
    acts = {}
    for stats in ("entry", "feature"):
        algo = BC(BCConfig(network=SMALL, batch_size=16, observation_statistics=stats),
                  (4, 3), ACT)
        algo.fit(data, 3, progress=False)
        assert algo.normalizer.mean.shape == ((4, 3) if stats == "entry" else (3,))
        acts[stats] = algo.act(data.observations[:5])
        # The statistics travel in the checkpoint.
        algo.save(tmp_path / f"{stats}.pt")
        clone = BC.from_checkpoint(tmp_path / f"{stats}.pt")
        np.testing.assert_allclose(clone.act(data.observations[:5]), acts[stats])
    assert not np.allclose(acts["entry"], acts["feature"])
