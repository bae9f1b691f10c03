"""SAC.train_online over vectorised environments, and the single-env path unchanged."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from rl_helpers import make_dataset

from ohio_opt.errors import InputError
from ohio_opt.rl import SAC, FineTuneSchedule, NetworkConfig, SACConfig
from ohio_opt.rl.pointmass import PointMassEnv
from ohio_opt.rl.sac import _Replay

SMALL = NetworkConfig(hidden_dims=(8, 8))


def _sac(**overrides) -> SAC:
    cfg = dict(network=SMALL, batch_size=8, warmup_steps=10, replay_capacity=500)
    cfg.update(overrides)
    return SAC(SACConfig(**cfg), (2,), (2,))


def _offline():
    data = make_dataset(n=64, obs_shape=(2,))
    data.observations = np.clip(data.observations, -1, 1)
    return data


def _reference_loop(sac: SAC, env, episodes: int, offline_dataset, seed: int) -> list[float]:
    """train_online's single-environment loop as it was before vector envs."""
    cfg, sched = sac.config, sac.config.schedule
    replay = _Replay(cfg.replay_capacity, sac.observation_shape, sac.action_shape)
    offline = sac.make_buffer(offline_dataset) if offline_dataset is not None else None
    returns, env_steps = [], 0
    low, high = env.action_space.low, env.action_space.high
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        done, total = False, 0.0
        ratio = sched.offline_ratio(episode) if offline is not None else 0.0
        sac._update_actor = offline is None or sched.update_actor(episode)
        while not done:
            if offline is None and env_steps < cfg.warmup_steps:
                action = sac._rng.uniform(low, high).astype(np.float32)
            else:
                action = sac.act(obs, deterministic=False)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            replay.add(obs, action, reward, next_obs, terminated)
            total += float(reward)
            obs, done = next_obs, bool(terminated or truncated)
            env_steps += 1
            if replay.size >= cfg.batch_size and (offline is not None
                                                  or env_steps >= cfg.warmup_steps):
                for _ in range(int(cfg.updates_per_step)):
                    sac._online_update(replay, offline, ratio)
        returns.append(total)
    sac._update_actor = True
    return returns


def _weights(sac: SAC) -> list[torch.Tensor]:
    return [p.detach().clone() for m in (sac.actor, sac.critic) for p in m.parameters()]


def _same(a: SAC, b: SAC) -> bool:
    return all(torch.equal(x, y) for x, y in zip(_weights(a), _weights(b), strict=True))


SCHEDULE = FineTuneSchedule(critic_only_episodes=1, offline_decay_episodes=3)


@pytest.mark.parametrize("finetune", [False, True], ids=["scratch", "finetune"])
def test_single_env_path_is_the_loop_before_vector_envs(finetune):
    offline = _offline() if finetune else None
    torch.manual_seed(0)
    new = _sac(schedule=SCHEDULE)
    got = new.train_online(PointMassEnv(horizon=6), 4, offline_dataset=offline, seed=3,
                           progress=False)
    torch.manual_seed(0)
    old = _sac(schedule=SCHEDULE)
    want = _reference_loop(old, PointMassEnv(horizon=6), 4, offline, seed=3)
    assert got == want
    assert new.total_updates == old.total_updates > 0 and _same(new, old)


@pytest.mark.parametrize("finetune", [False, True], ids=["scratch", "finetune"])
def test_vector_env_of_one_is_the_single_env(finetune):
    offline = _offline() if finetune else None
    torch.manual_seed(0)
    single = _sac(schedule=SCHEDULE)
    a = single.train_online(PointMassEnv(horizon=6), 4, offline_dataset=offline, seed=3,
                            progress=False)
    torch.manual_seed(0)
    vec = _sac(schedule=SCHEDULE)
    env = SyncVectorEnv([lambda: PointMassEnv(horizon=6)])
    b = vec.train_online(env, 4, offline_dataset=offline, seed=3, progress=False)
    assert a == b and single.total_updates == vec.total_updates and _same(single, vec)


def test_vector_env_keeps_the_update_to_data_ratio_and_the_episode_bookkeeping():
    n, horizon = 4, 5
    sac = _sac(warmup_steps=8, schedule=FineTuneSchedule(critic_only_episodes=4,
                                                         offline_decay_episodes=8))
    seen: list[tuple[int, float, bool]] = []
    env = SyncVectorEnv([lambda: PointMassEnv(horizon=horizon) for _ in range(n)])
    returns = sac.train_online(
        env, 12, offline_dataset=_offline(), seed=0, progress=False,
        callback=lambda e, ret: seen.append((e, ret, sac._update_actor)))
    assert len(returns) == 12 and [e for e, _, _ in seen] == list(range(12))
    assert [r for _, r, _ in seen] == returns
    # One update per transition once the replay holds a batch (8: the 2nd vector step).
    assert sac.total_updates == 12 * horizon - n
    # The actor waits critic_only_episodes = 4 episodes: the first round of 4.
    assert [u for _, _, u in seen] == [False] * 4 + [True] * 8
    # Each round's episodes are different episodes (seeds seed + i), not copies.
    assert len(set(returns[:4])) == 4


def test_fractional_updates_and_the_online_batch_size(monkeypatch):
    sizes: list[int] = []
    sac = _sac(warmup_steps=16, updates_per_step=0.25, online_batch_size=12)
    original = sac.update_sampled

    def record(batch):
        sizes.append(len(batch["rewards"]))
        return original(batch)

    monkeypatch.setattr(sac, "update_sampled", record)
    env = SyncVectorEnv([lambda: PointMassEnv(horizon=6) for _ in range(8)])
    sac.train_online(env, 16, seed=0, progress=False)
    # 8 transitions per vector step x 0.25 = 2 updates per step, from the 2nd step (16
    # warm-up transitions) on: 12 steps in 2 rounds of 6, 11 of them learning.
    assert sizes == [12] * 22 and sac.total_updates == 22


def test_vector_episodes_must_fill_whole_rounds():
    env = SyncVectorEnv([lambda: PointMassEnv(horizon=3) for _ in range(4)])
    with pytest.raises(InputError, match="multiple of the vectorised env's num_envs"):
        _sac().train_online(env, 6, progress=False)


def _uneven(mode: AutoresetMode) -> SyncVectorEnv:
    return SyncVectorEnv([lambda: PointMassEnv(horizon=3), lambda: PointMassEnv(horizon=5)],
                         autoreset_mode=mode)


def test_uneven_episodes_give_the_same_training_under_both_autoresets():
    runs = []
    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        torch.manual_seed(0)
        sac = _sac(warmup_steps=4, batch_size=4)
        returns = sac.train_online(_uneven(mode), 2, seed=1, progress=False)
        runs.append((sac, returns))
    (a, ra), (b, rb) = runs
    # One round (the autoresets draw the sub-environments' next starts at different
    # steps, so later rounds start elsewhere): only each episode's own 3 + 5 transitions
    # count, one update each once the replay holds the batch of 4 (the 2nd step).
    assert ra == rb and a.total_updates == b.total_updates == 6 and _same(a, b)
    # The SAME_STEP env's final observations are used, not the reset ones: a wrong
    # next observation would change the critic.
    torch.manual_seed(0)
    env = _uneven(AutoresetMode.SAME_STEP)
    env.metadata = {**env.metadata, "autoreset_mode": AutoresetMode.NEXT_STEP}
    wrong = _sac(warmup_steps=4, batch_size=4)
    wrong.train_online(env, 2, seed=1, progress=False)
    assert not _same(a, wrong)


def test_uneven_episodes_without_autoreset_are_refused():
    with pytest.raises(InputError, match="autoreset_mode=NEXT_STEP"):
        _sac().train_online(_uneven(AutoresetMode.DISABLED), 2, progress=False)


def test_replay_add_batch_is_add_in_sequence():
    rng = np.random.default_rng(0)
    one, many = _Replay(7, (3,), (2,)), _Replay(7, (3,), (2,))
    for n in (3, 5, 9, 2):
        obs, nxt = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        act, rew, term = rng.normal(size=(n, 2)), rng.normal(size=n), rng.random(n) < 0.5
        for i in range(n):
            one.add(obs[i], act[i], rew[i], nxt[i], term[i])
        many.add_batch(obs, act, rew, nxt, term)
        assert (one.pos, one.size) == (many.pos, many.size)
        for field in ("obs", "next_obs", "actions", "rewards", "terminals"):
            np.testing.assert_array_equal(getattr(one, field), getattr(many, field))


def test_online_settings_are_checked():
    with pytest.raises(InputError, match="updates_per_step"):
        SACConfig(updates_per_step=0)
    with pytest.raises(InputError, match="online_batch_size"):
        SACConfig(online_batch_size=0)


def test_a_batched_env_without_gymnasium_metadata_is_stepped_as_next_step():
    class Batched:
        """Two point masses side by side, no gymnasium base class."""

        num_envs = 2
        single_action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

        def __init__(self):
            self.envs = [PointMassEnv(horizon=4), PointMassEnv(horizon=4)]

        def reset(self, seed=None):
            out = [e.reset(seed=None if seed is None else seed + i)[0]
                   for i, e in enumerate(self.envs)]
            return np.stack(out), {}

        def step(self, actions):
            steps = [e.step(a) for e, a in zip(self.envs, actions, strict=True)]
            obs, rew, term, trunc = (np.array([s[k] for s in steps]) for k in range(4))
            return obs, rew, term, trunc, {}

    torch.manual_seed(0)
    a = _sac(warmup_steps=4)
    ra = a.train_online(Batched(), 4, seed=2, progress=False)
    torch.manual_seed(0)
    b = _sac(warmup_steps=4)
    rb = b.train_online(SyncVectorEnv([lambda: PointMassEnv(horizon=4)] * 2), 4, seed=2,
                        progress=False)
    assert ra == rb and _same(a, b)


def test_online_batches_are_drawn_onto_the_learners_device():
    replay = _Replay(50, (2,), (2,))
    rng = np.random.default_rng(0)
    replay.add_batch(rng.normal(size=(20, 2)), rng.normal(size=(20, 2)), np.ones(20),
                     rng.normal(size=(20, 2)), np.zeros(20))
    on_meta = replay.sample(5, rng, torch.device("meta"))
    assert all(t.device.type == "meta" for t in on_meta.values())
    sac = _sac()
    asked = []
    real_sample = replay.sample

    def spy(n, rng, device="cpu"):
        asked.append(torch.device(device))
        return real_sample(n, rng, device)

    replay.sample = spy
    sac._online_update(replay, None, 0.0)
    assert asked == [sac.device]
