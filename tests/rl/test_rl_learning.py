"""Learning tests that can fail, on the point-mass task with a known optimal return.

Scores are normalised D4RL-style on the same 100 evaluation start states:
``100 · (R - R_random) / (R_optimal - R_random)``, with R_optimal the closed-form optimum
(see ``ohio_opt.rl.pointmass``) and R_random the uniform-random policy's return.
Seeds are fixed; the margins are stated beside each assertion.
"""

from __future__ import annotations

import numpy as np
import pytest

from ohio_opt.evaluate import normalised_score
from ohio_opt.rl import BC, IQL, BCConfig, IQLConfig, NetworkConfig
from ohio_opt.rl import pointmass as pm

NET = NetworkConfig(hidden_dims=(64, 64))
EVAL_EPISODES, EVAL_SEED = 100, 3
#: BC on expert data must reach this share of the optimum (90%).
BC_EXPERT_MIN_SCORE = 90.0
#: IQL on mixed data must beat BC on the same data by this many points.
IQL_OVER_BC_MARGIN = 25.0


def _uniform(seed: int):
    rng = np.random.default_rng(seed)
    return lambda x: rng.uniform(-1.0, 1.0, x.shape)


def _random_returns() -> np.ndarray:
    return pm.collect(_uniform(9), EVAL_EPISODES, seed=EVAL_SEED)["returns"]


def score(algo) -> float:
    ev = pm.collect(lambda x: algo.act(x), EVAL_EPISODES, seed=EVAL_SEED)
    return normalised_score(ev["returns"], ev["optimal_returns"], random=_random_returns())


def expert_data(episodes: int = 100) -> dict:
    return pm.collect(pm.expert_action, episodes, seed=1)


def mixed_data() -> dict:
    """25% expert episodes, 75% uniform-random ones."""
    expert = expert_data(100)
    random = pm.collect(_uniform(2), 300, seed=2)
    return {k: np.concatenate([expert[k], random[k]]) for k in expert}


def test_optimal_return_is_what_the_expert_gets():
    data = expert_data(50)
    np.testing.assert_allclose(data["returns"], data["optimal_returns"], atol=1e-4)
    # And no other policy beats it (a perturbed expert is strictly worse on average).
    noisy = pm.collect(lambda x: pm.expert_action(x) + 0.3 * np.sin(7 * x), 50, seed=1)
    assert noisy["returns"].mean() < data["returns"].mean()


def test_bc_on_expert_data_reaches_90_percent():
    bc = BC(BCConfig(network=NET, seed=0), (2,), (2,))
    bc.fit(expert_data(), 1000, progress=False)
    # Measured when written: 99.6.
    assert score(bc) >= BC_EXPERT_MIN_SCORE


@pytest.fixture(scope="module")
def bc_mixed_score() -> float:
    bc = BC(BCConfig(network=NET, seed=0), (2,), (2,))
    bc.fit(mixed_data(), 1500, progress=False)
    return score(bc)


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_iql_on_mixed_data_beats_bc(bc_mixed_score, precision):
    config = IQLConfig(network=NET, seed=0, expectile=0.9, temperature=3.0,
                       actor_learning_rate=3e-4, precision=precision)
    iql = IQL(config, (2,), (2,))
    iql.fit(mixed_data(), 1500, progress=False)
    iql_score = score(iql)
    # Measured when written: IQL 81.7 (bfloat16: 81.8), BC 18.8 (BC imitates the average,
    # slow, action of the mixture).
    assert iql_score >= bc_mixed_score + IQL_OVER_BC_MARGIN, (iql_score, bc_mixed_score)
