"""ohio-opt: offline hierarchical reinforcement learning via inverse optimization.

Declare a low-level controller and the dynamics in CasADi symbols (or an
``ImplicitPolicy`` from cvxpy) and gather them, with the horizon, the observation maps and
the goal bounds, in one :class:`Hierarchy`; relabel a low-level dataset into a high-level
one with ``relabel(trajectories, hierarchy)`` (its inverse is ``derive_inverse`` of the
controller), train a high-level policy offline with ``ohio_opt.rl``, deploy it with
``HierarchicalAgent.from_hierarchy(hierarchy, policy, dataset=high)`` (or an end-to-end
baseline with :class:`EndToEndAgent`) and score it with :func:`evaluate`.

``import ohio_opt`` is kept light: torch is imported only by ``ohio_opt.rl`` (and the
solvers' torch layer, ``ohio_opt.solvers.torch_layers``); the agents call a trained
algorithm through its ``act``. The gymnasium wrappers ``GoalConditionedEnv`` and
``SupportActionEnv`` live in ``ohio_opt.envs``, which imports gymnasium, and are not
exported here.
"""

from ._version import __version__
from .agent import ActionSupport, EndToEndAgent, HierarchicalAgent
from .datasets import HighLevelDataset, Trajectories
from .declarations import Dynamics, ExplicitPolicy, ImplicitPolicy
from .errors import (
    DatasetError,
    DeclarationError,
    IdentifiabilityWarning,
    InputError,
    InverseError,
    MethodNotApplicableError,
    OhioError,
)
from .evaluate import EvaluationResult, evaluate, normalised_score
from .hierarchy import Hierarchy
from .inverse import METHODS, Inverse, InverseResult, derive_inverse
from .inverse.calibrate import CalibrationResult, calibrate
from .relabel import relabel

__all__ = [
    "Dynamics",
    "ExplicitPolicy",
    "ImplicitPolicy",
    "derive_inverse",
    "Hierarchy",
    "Inverse",
    "InverseResult",
    "METHODS",
    "calibrate",
    "CalibrationResult",
    "Trajectories",
    "HighLevelDataset",
    "relabel",
    "ActionSupport",
    "HierarchicalAgent",
    "EndToEndAgent",
    "evaluate",
    "normalised_score",
    "EvaluationResult",
    "OhioError",
    "DeclarationError",
    "InverseError",
    "MethodNotApplicableError",
    "InputError",
    "DatasetError",
    "IdentifiabilityWarning",
    "__version__",
]
