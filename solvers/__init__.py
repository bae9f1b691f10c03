"""ohio_opt.solvers: LP, QP and NLP solving with KKT sensitivities and the inverse LP.

A library other optimisation projects can use on its own: it imports nothing else of
ohio-opt. Backends, each imported lazily where it is used:

- :class:`LinearProgram`: HiGHS (``highspy``); a sparse model built once and re-solved
  with changed costs, right-hand sides or bounds, hot-starting the dual simplex.
- :class:`NetworkFlow`, :func:`detect_network`, :func:`solve_lp_auto`: OR-Tools
  ``SimpleMinCostFlow`` (exact on integral data); LPs with node-arc incidence structure
  are dispatched to it automatically, HiGHS is the fallback and cross-check.
- :class:`QuadraticProgram`: proxsuite (ProxQP), dense or sparse; batches through
  ``BatchQP`` and ``solve_in_parallel``.
- :func:`solve_dense_qp_batch`: numpy; a batched Mehrotra interior-point method for many
  small dense QPs at once (the default forward pass of ``QPLayer``).
- :class:`NonlinearProgram`: CasADi ``nlpsol`` with IPOPT; batches through a threaded
  ``Function.map``; sensitivities from CasADi.
- :func:`qp_sensitivity`, :func:`lp_sensitivity`, :func:`kkt_vjp`, :func:`polish`: numpy;
  the implicit function theorem on the active-set KKT system (QP) or the optimal basis
  (LP), stacked over batches.
- :class:`InverseLP`: closed form (tight constraints) plus HiGHS LPs.
- ``ohio_opt.solvers.torch_layers`` (``QPLayer``, ``LPLayer``): the only module that
  imports torch; import it explicitly, so that ``import ohio_opt.solvers`` stays
  torch-free.

Every solve reports a :class:`Status`; batched solves report one per instance and never
fail as a whole because one instance is infeasible, unbounded or has NaN data. Malformed
input raises a :class:`SolverError` (a ``ValueError``) whose message says what to fix.
"""

from .batch_qp import BatchIPMResult, solve_dense_qp_batch
from .complete_graph import CompleteGraphReduction
from .inverse_lp import InverseLP, InverseLPResult, InverseLPSettings
from .lp import Basis, LinearProgram, LPBatchResult, LPResult, LPSettings
from .network_flow import FlowResult, NetworkFlow
from .network_lp import LPNetwork, detect_network, solve_lp_auto
from .nlp import NLPBatchResult, NLPResult, NLPSettings, NonlinearProgram
from .qp import QPBatchResult, QPResult, QPSettings, QuadraticProgram
from .sensitivity import (
    LPSensitivity,
    QPSensitivity,
    SensitivityStatus,
    kkt_vjp,
    lp_sensitivity,
    polish,
    qp_sensitivity,
)
from .status import (
    NotApplicableError,
    SolveFailedError,
    SolverError,
    SolverInputError,
    SolverTypeError,
    Status,
)

__all__ = [
    "Status",
    "SolverError",
    "SolverInputError",
    "SolverTypeError",
    "NotApplicableError",
    "SolveFailedError",
    "LinearProgram",
    "LPSettings",
    "LPResult",
    "LPBatchResult",
    "Basis",
    "NetworkFlow",
    "FlowResult",
    "LPNetwork",
    "CompleteGraphReduction",
    "detect_network",
    "solve_lp_auto",
    "QuadraticProgram",
    "QPSettings",
    "QPResult",
    "QPBatchResult",
    "solve_dense_qp_batch",
    "BatchIPMResult",
    "NonlinearProgram",
    "NLPSettings",
    "NLPResult",
    "NLPBatchResult",
    "SensitivityStatus",
    "QPSensitivity",
    "LPSensitivity",
    "qp_sensitivity",
    "lp_sensitivity",
    "kkt_vjp",
    "polish",
    "InverseLP",
    "InverseLPSettings",
    "InverseLPResult",
]
