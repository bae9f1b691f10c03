"""Checks across declarations: ``check_finite_constants``, which ``derive_inverse`` runs."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import DeclarationError
from ._symbols import _nonfinite_constants
from .dynamics import Dynamics
from .explicit import ExplicitPolicy
from .implicit import ImplicitPolicy

__all__ = ["check_finite_constants"]


def check_finite_constants(declaration: Any, label: str) -> None:
    """Refuse a declaration whose expressions contain NaN (or misplaced infinite) constants.

    A NaN gain or an infinite coefficient makes every recovered goal NaN (or the linear
    algebra fail); ``derive_inverse`` calls this on each policy and dynamics, ``label``
    naming it in the message ("policy", "policy[2]", "dynamics").
    """
    if isinstance(declaration, Dynamics):
        inputs = [declaration.state, declaration.action, *declaration.params]
        outputs, what, allow_inf = [declaration.next_state], "next_state", False
    elif isinstance(declaration, ExplicitPolicy):
        inputs = [declaration.state, declaration.goal, *declaration.params]
        outputs, what, allow_inf = [declaration.action], "action", False
    elif isinstance(declaration, ImplicitPolicy):
        inputs = [declaration.state, declaration.goal, declaration.action,
                  *declaration.auxiliaries, *declaration.params]
        outputs = [declaration.objective, declaration.constraint_expr]
        what, allow_inf = "objective or constraints", True
    else:
        return
    bad = _nonfinite_constants(inputs, outputs, allow_inf=allow_inf)
    if bad:
        kinds = sorted({"nan" if np.isnan(v) else ("inf" if v > 0 else "-inf") for v in bad})
        raise DeclarationError(
            f"the {label} ({type(declaration).__name__}) has {len(bad)} non-finite "
            f"constant(s) ({', '.join(kinds)}) in its {what}: a gain, matrix or offset it "
            f"was built from is not finite. Check the numbers it was declared with (for "
            f"instance np.isfinite(K).all()) and declare it again."
        )
