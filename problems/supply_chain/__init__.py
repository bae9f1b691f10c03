"""Supply-chain inventory control: one warehouse (factory) and N stores (the paper's
network domain; configurations 1W3S, 1W10S and the transfer setting 1W10S-CAP).

Modules: ``config`` (settings), ``env`` (vectorised simulator, gymnasium environment,
networkx graph), ``controller`` (the low-level LP declared as an ``ImplicitPolicy``, its
``dual_lp`` inverse and batched ``evaluate`` for ``ohio_opt`` agents), ``policies`` (order-up-to
heuristic with grid search, MPC and MPC-Oracle MILPs in HiGHS), ``collect`` (rollouts,
evaluation, datasets, relabelling) and ``agents`` (the end-to-end baseline's datasets,
bounds and deployment, SAC's environments and online training; it imports torch, so it
is imported explicitly: ``from ohio_opt.problems.supply_chain import agents``).

Choices where the paper is silent or differs from its research code:

- Parameters are the paper's appendix tables, with its backorder cost 1.5 for both 1W3S
  and 1W10S (the code used 1 for 1W3S): the tables are what the paper reports, and the
  normalised score divides the difference out largely. 1W10S's demand noise, not in its
  table, is 2 as for 1W3S.
- Demand is the paper's ``floor(d_max/2 (1 + cos(f pi (2r + t)/T)) + U(0, d_var))`` with
  ``T = 30`` (the code used integer noise in {-2..1} and period 31): the paper's form is
  the documented one, and its noise has a known mean the MPC forecast can use.
- Initial stock is the code's (10 per 1W3S store, 5 per 1W10S store); the warehouse
  starts empty (neither source says otherwise).
- Stock above a capacity is discarded at 1.5 x price = 22.5 per unit (the code's
  number; the paper gives none). Shipments beyond the warehouse stock are scaled down
  proportionally, not processed in random order as in the code, so that rollouts are
  deterministic given the seed; the code's extra penalty of 6 per unit ordered beyond
  the stock is off by default (``unshippable_penalty``), as in the paper's reward. Both
  events are counted as constraint violations in ``info``.
- Each step's demand is revealed before acting, so a store's stock after its sales is
  known to the LP; with travel and production time 1, shipments and production are in
  stock at the next step. Longer delays are refused (the LP would no longer be exact).
- Observations are node features (stock, stock after this step's sales, demand, backlog,
  capacity, storage cost, warehouse flag, production capacity, steps left, 10 steps of
  expected demand) and edge features (travel time, transport cost). Nothing is in transit
  when acting (delays of 1), so "incoming flows for the coming steps" as node features would
  be identically zero and are left out.
- The store goal is the desired inflow (the code's semantics), which is what makes the
  appendix's closed-form inverse "store goal = incoming flow".
- The LP is lexicographic as in the code (store-capacity excess first, then L1
  deviations), solved as one LP with a weight that provably gives the same solutions
  (``controller.CAPACITY_WEIGHT``); warehouse capacity is a hard row.
- MPC: a MILP over 10 steps (integer production and shipments) on the demand's expected
  value rounded to integers (unbiased up to rounding); MPC-Oracle: the same on the
  realised demand.
"""

from .collect import (
    BEHAVIOUR_POLICIES,
    EvaluationResult,
    behaviour_policy,
    collect,
    evaluate,
    relabel_dataset,
)
from .config import CONFIGS, SupplyChainConfig, get_config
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
    sample_demand,
    sample_demands,
)
from .policies import GridSearchResult, MPCPolicy, OrderUpToPolicy, grid_search_order_up_to

__all__ = [
    "BEHAVIOUR_POLICIES",
    "CAPACITY_WEIGHT",
    "CONFIGS",
    "FEATURES",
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
    "relabel_dataset",
    "sample_demand",
    "sample_demands",
]
