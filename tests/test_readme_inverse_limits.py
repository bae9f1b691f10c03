"""docs/inverse_limits.md (what an inverse can and cannot tell): its block runs and says what
it claims."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

import ohio_opt as oo

README = Path(__file__).resolve().parents[1] / "docs" / "inverse_limits.md"


def _block() -> str:
    text = README.read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, re.S)
              if "A set-valued inverse" in b]
    assert len(blocks) == 1
    return blocks[0]


def test_inverse_limits_block_reports_ranges_non_unique_goals_and_the_prior_choice():
    scope: dict = {}
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        exec(compile(_block(), "README inverse limits", "exec"), scope)
    S, G, res = scope["S"], scope["G"], scope["res"]
    lo, hi = scope["lo"], scope["hi"]
    # a = min(s + g/2, 1): where the cap binds, every g >= 2 (1 - s) gives the action.
    capped = S[:, 0] + G[:, 0] / 2 >= 1
    assert 0 < capped.sum() < len(S)
    assert res.converged.all()
    np.testing.assert_array_equal(~res.determined, capped)
    np.testing.assert_allclose(lo[capped], 2 * (1 - S[capped, 0]), atol=1e-6)
    assert np.isinf(hi[capped]).all()
    np.testing.assert_allclose(res.goals[~capped], G[~capped], atol=1e-6)
    np.testing.assert_allclose(lo[~capped], hi[~capped])
    # The square: every goal non-unique; the prior toward +u[0] recovers the truth.
    res2, res3, U = scope["res2"], scope["res3"], scope["U"]
    assert res2.non_unique.all() and not res2.determined.any()
    np.testing.assert_allclose(np.abs(res2.goals), U, atol=1e-6)
    np.testing.assert_allclose(res3.goals, U, atol=1e-5)
    messages = [str(w.message) for w in record
                if issubclass(w.category, oo.IdentifiabilityWarning)]
    assert any("set-valued" in m for m in messages)
    assert any("not unique" in m for m in messages)
