"""Supply-chain inventory control: one warehouse (factory) and N stores (the paper's
network domain; configurations 1W3S, 1W10S and the transfer setting 1W10S-CAP).

Modules: ``config`` (settings), ``env`` (vectorised simulator, gymnasium environment,
networkx graph), ``controller`` (the low-level LP declared as an ``ImplicitPolicy``, its
``dual_lp`` inverse and batched ``evaluate`` for ``ohio_opt`` agents), ``policies`` (order-up-to
heuristic with grid search, MPC and MPC-Oracle MILPs in HiGHS), ``collect`` (rollouts,
evaluation, datasets, relabelling) and ``agents`` (the end-to-end baseline's datasets,
bounds and deployment, SAC's environments and online training; it imports torch, so it
is imported explicitly: ``from ohio_opt.problems.supply_chain import agents``) and
``experiment`` (the paper's Table 5 as a grid of cells for ``ohio_opt.experiments``:
``DOMAIN``, run with ``ohio run supply_chain --preset P``).

Two variants of every setting (``get_config(name, variant=...)``): ``"research_code"``
(the default, the environment of the paper's research code, which produced its Table 5)
and ``"paper_text"`` (the environment as the paper's text describes it). How they differ,
and what is common to both, is specified in docs/supply_chain.md in the repository.
"""

from .collect import (
    BEHAVIOUR_POLICIES,
    PAPER_HEURISTIC_LEVELS,
    EvaluationResult,
    behaviour_policy,
    collect,
    evaluate,
    paper_heuristic,
    relabel_dataset,
)
from .config import CONFIGS, VARIANTS, SupplyChainConfig, get_config
from .controller import (
    CAPACITY_WEIGHT,
    ControllerResult,
    LPController,
)
from .env import (
    FEATURES,
    SupplyChainBatchEnv,
    SupplyChainEnv,
    SupplyChainSimulator,
    build_graph,
    controller_state,
    expected_demand,
    graph_arrays,
    minimum_demand,
    sample_demand,
    sample_demands,
)
from .policies import GridSearchResult, MPCPolicy, OrderUpToPolicy, grid_search_order_up_to

__all__ = [
    "BEHAVIOUR_POLICIES",
    "CAPACITY_WEIGHT",
    "CONFIGS",
    "FEATURES",
    "PAPER_HEURISTIC_LEVELS",
    "VARIANTS",
    "ControllerResult",
    "EvaluationResult",
    "GridSearchResult",
    "LPController",
    "MPCPolicy",
    "OrderUpToPolicy",
    "SupplyChainConfig",
    "SupplyChainBatchEnv",
    "SupplyChainEnv",
    "SupplyChainSimulator",
    "behaviour_policy",
    "build_graph",
    "collect",
    "controller_state",
    "evaluate",
    "expected_demand",
    "get_config",
    "graph_arrays",
    "grid_search_order_up_to",
    "minimum_demand",
    "paper_heuristic",
    "relabel_dataset",
    "sample_demand",
    "sample_demands",
]
