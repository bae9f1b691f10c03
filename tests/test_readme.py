"""The README's end-to-end block and docs/inverse.md's blocks run as printed."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
INVERSE = ROOT / "docs" / "inverse.md"


def _block_containing(path: Path, marker: str) -> str:
    blocks = [b for b in re.findall(r"```python\n(.*?)```", path.read_text(), re.S)
              if marker in b]
    assert len(blocks) == 1, f"expected one block of {path.name} with {marker!r}"
    return blocks[0]


def test_readme_is_short_and_names_the_two_commands():
    text = README.read_text()
    assert len(text.splitlines()) <= 150
    assert "make demo" in text and "make test" in text
    # Every page the README and the docs link to exists.
    for page in (README, *sorted((ROOT / "docs").glob("*.md"))):
        for link in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" not in link:
                assert (page.parent / link).exists(), (page.name, link)


def test_readme_end_to_end_block_declares_derives_relabels_fits_and_deploys():
    from ohio_opt.rl import pointmass as pm

    block = _block_containing(README, "HierarchicalAgent.from_hierarchy")
    for step in ("oo.Hierarchy(", "inverse()", "oo.relabel(", ".fit(", "oo.evaluate("):
        assert step in block, step
    assert len(block.strip().splitlines()) <= 25
    scope: dict = {}
    exec(compile(block, "README end to end", "exec"), scope)
    inverse, high, result = scope["inverse"], scope["high"], scope["result"]
    assert inverse.method == "analytic"
    # One window per 5 low-level steps of every 20-step episode, goals scaled to [-1, 1].
    assert len(high) == 200 * (pm.HORIZON // 5)
    assert np.all(np.abs(high.actions) <= 1)
    # The deployed agent reaches the origin far better than standing still does.
    env = pm.PointMassEnv()
    still = []
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        still.append(-pm.HORIZON * float(np.linalg.norm(obs)))
    assert result.returns.shape == (20,)
    assert result.returns.mean() > 0.5 * np.mean(still)


def test_inverse_quickstart_runs():
    block = re.search(r"```python\n(.*?)```", INVERSE.read_text(), re.S)
    assert block is not None
    scope: dict = {}
    exec(compile(block.group(1), "docs/inverse.md quickstart", "exec"), scope)
    res, inverse = scope["res"], scope["inverse"]
    assert inverse.method == "analytic"
    assert res.goals.shape == (1000, 2) and res.converged.all()
    np.testing.assert_allclose(inverse.forward(scope["S0"], res.goals), scope["ST"], atol=1e-9)


def test_mpc_example_runs_and_recovers_the_targets():
    block = _block_containing(INVERSE, "action=U[:, 0]")
    scope: dict = {}
    exec(compile(block, "docs/inverse.md MPC example", "exec"), scope)
    policy, inverse, res = scope["policy"], scope["inverse"], scope["res"]
    assert (policy.n_action, policy.n_decision) == (1, 17) and inverse.method == "kkt"
    assert res.converged.all()
    np.testing.assert_allclose(res.goals, scope["R"], atol=1e-6)
    # The forward map is cvxpy's own first move.
    mpc, x0, r, U, S, R = (scope[k] for k in ("mpc", "x0", "r", "U", "S", "R"))
    for i in range(3):
        x0.value, r.value = S[i], R[i]
        mpc.solve()
        np.testing.assert_allclose(scope["moves"][i, 0], U.value[0, 0], atol=1e-5)
