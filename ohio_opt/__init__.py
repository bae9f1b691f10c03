"""ohio-opt: offline hierarchical reinforcement learning via inverse optimization.

Declare a low-level controller and the dynamics in CasADi symbols, call
:func:`derive_inverse`, relabel a low-level dataset into a high-level one with
:func:`relabel`, and train a high-level policy offline with ``ohio_opt.rl``.

``import ohio_opt`` is kept light: torch is only imported by ``ohio_opt.rl`` and the agent.
"""

from .datasets import HighLevelDataset, Trajectories
from .errors import (
    DatasetError,
    DeclarationError,
    IdentifiabilityWarning,
    InputError,
    InverseError,
    MethodNotApplicableError,
    OhioError,
)
from .inverse import METHODS, Inverse, InverseResult, derive_inverse
from .relabel import relabel
from .symbolic import Dynamics, ExplicitPolicy, ImplicitPolicy

__version__ = "0.1.0"

__all__ = [
    "Dynamics",
    "ExplicitPolicy",
    "ImplicitPolicy",
    "derive_inverse",
    "Inverse",
    "InverseResult",
    "METHODS",
    "Trajectories",
    "HighLevelDataset",
    "relabel",
    "OhioError",
    "DeclarationError",
    "InverseError",
    "MethodNotApplicableError",
    "InputError",
    "DatasetError",
    "IdentifiabilityWarning",
    "__version__",
]
