"""The validation hook of ``fit`` and ``SAC.train_online``: a score every K updates (or
episodes), kept in ``validation_curve`` and in checkpoints, and nothing when unused."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from rl_helpers import make_dataset

from ohio_opt.errors import InputError
from ohio_opt.rl import BC, IQL, SAC, BCConfig, IQLConfig, SACConfig
from ohio_opt.rl.pointmass import PointMassEnv


def _bc(seed: int = 0) -> BC:
    return BC(BCConfig(seed=seed, batch_size=32, log_interval=1000), (3,), (2,))


def test_fit_scores_at_the_start_every_k_updates_and_at_the_end():
    calls: list[int] = []

    def score(algo: BC) -> float:
        calls.append(algo.total_updates)
        return float(-np.mean((algo.act(np.zeros((4, 3))) - 0.5) ** 2))

    bc = _bc()
    bc.fit(make_dataset(), 25, progress=False, validate=score, validate_every=10)
    assert calls == [0, 10, 20, 25]
    assert [step for step, _ in bc.validation_curve] == [0, 10, 20, 25]
    assert all(isinstance(v, float) and np.isfinite(v) for _, v in bc.validation_curve)


def test_validation_changes_nothing_of_training_and_costs_nothing_unused():
    data = make_dataset()
    plain, hooked = _bc(), _bc()
    plain.fit(data, 30, progress=False)
    hooked.fit(data, 30, progress=False, validate=lambda a: float(a.act(np.zeros(3))[0]),
               validate_every=7)
    assert plain.validation_curve == []
    for p, q in zip(plain.actor.parameters(), hooked.actor.parameters(), strict=True):
        assert torch.equal(p, q)


def test_the_curve_survives_a_checkpoint_and_an_interrupted_run(tmp_path):
    data = make_dataset()
    path = tmp_path / "iql.pt"
    cfg = IQLConfig(seed=1, batch_size=32, log_interval=1000)

    def score(algo: IQL) -> float:
        return float(np.sum(algo.act(np.ones(3))))

    whole = IQL(cfg, (3,), (2,))
    whole.fit(data, 20, progress=False, validate=score, validate_every=5)
    first = IQL(cfg, (3,), (2,))
    first.fit(data, 10, checkpoint_path=path, checkpoint_interval=5, progress=False,
              validate=score, validate_every=5)
    resumed = IQL(cfg, (3,), (2,))
    resumed.fit(data, 20, checkpoint_path=path, checkpoint_interval=5, progress=False,
                validate=score, validate_every=5)
    assert [s for s, _ in resumed.validation_curve] == [0, 5, 10, 15, 20]
    np.testing.assert_allclose(resumed.validation_curve, whole.validation_curve, rtol=1e-6)
    loaded = IQL.from_checkpoint(path)
    assert loaded.validation_curve == resumed.validation_curve


def test_bad_validation_settings_are_refused_with_what_to_do():
    bc = _bc()
    with pytest.raises(InputError, match="validate_every"):
        bc.fit(make_dataset(), 5, progress=False, validate=lambda a: 0.0)
    with pytest.raises(InputError, match="validate_every must be a positive"):
        bc.fit(make_dataset(), 5, progress=False, validate=lambda a: 0.0, validate_every=0)
    with pytest.raises(InputError, match="finite"):
        bc.fit(make_dataset(), 5, progress=False, validate=lambda a: float("nan"),
               validate_every=2)


def test_sac_online_scores_every_k_episodes():
    env = PointMassEnv(horizon=10)
    sac = SAC(SACConfig(seed=0, batch_size=16, warmup_steps=20), env.observation_space,
              env.action_space)
    seen: list[int] = []

    def score(algo: SAC) -> float:
        seen.append(len(seen))
        return float(np.sum(algo.act(np.zeros(2))))

    sac.train_online(env, 5, progress=False, validate=score, validate_every=2)
    assert [step for step, _ in sac.validation_curve] == [0, 2, 4, 5]
    assert len(seen) == 4


def test_sac_validates_a_vectorised_run_after_the_rounds_that_cross_an_interval():
    from gymnasium.vector import SyncVectorEnv

    env = SyncVectorEnv([lambda: PointMassEnv(horizon=6) for _ in range(2)])
    sac = SAC(SACConfig(seed=0, batch_size=8, warmup_steps=10), (2,), (2,))
    sac.train_online(env, 8, progress=False, validate=lambda a: float(a.total_updates),
                     validate_every=3)
    # Rounds end after 2, 4, 6 and 8 episodes; 4 and 6 cross 3 and 6, 8 is the last.
    assert [s for s, _ in sac.validation_curve] == [0, 4, 6, 8]
    updates = [v for _, v in sac.validation_curve]
    assert updates == sorted(updates) and updates[-1] == sac.total_updates


def test_online_training_without_validation_keeps_no_curve():
    env = PointMassEnv(horizon=5)
    sac = SAC(SACConfig(seed=0, batch_size=8, warmup_steps=10), (2,), (2,))
    sac.train_online(env, 2, progress=False)
    assert sac.validation_curve == []
