"""The README's code blocks (the quickstart and the MPC example) run as printed."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_quickstart_runs():
    text = README.read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S)
    assert block is not None
    scope: dict = {}
    exec(compile(block.group(1), "README quickstart", "exec"), scope)
    res, inverse = scope["res"], scope["inverse"]
    assert inverse.method == "analytic"
    assert res.goals.shape == (1000, 2) and res.converged.all()
    np.testing.assert_allclose(inverse.forward(scope["S0"], res.goals), scope["ST"], atol=1e-9)
    assert "make demo" in text and "make test" in text


def _block_containing(text: str, marker: str) -> str:
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, re.S) if marker in b]
    assert len(blocks) == 1, f"expected one README block with {marker!r}"
    return blocks[0]


def test_mpc_example_runs_and_recovers_the_targets():
    block = _block_containing(README.read_text(), "action=U[:, 0]")
    scope: dict = {}
    exec(compile(block, "README MPC example", "exec"), scope)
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
