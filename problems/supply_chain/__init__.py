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

Two variants of every setting (``get_config(name, variant=...)``). The default,
``"research_code"``, is the environment of the paper's research code, which produced the
paper's Table 5; ``"paper_text"`` is the environment as the paper's text describes it.
Where they differ:

- Holding cost: research code, on the stock after sales (stores) and after shipping
  (warehouse), so units in transit pay only transport; paper text, on the stock at the
  end of the step, arrivals included.
- Store capacity: research code, soft: stock above it after sales is kept and charged
  1.5 x price = 22.5 per unit and step, and the MPC plans with a capacity slack that it
  minimises first (lexicographically, ``policies.MPC_SLACK_WEIGHT``); paper text, stock
  above it after arrivals is discarded at 22.5 per unit and the MPC treats it as a hard
  bound (which caps a store's sales per step at its capacity).
- Demand: research code, ``max(0, round(m_t + k))`` with integer ``k`` uniform in
  ``{-d_var, ..., d_var - 1}`` and ``m_t = d_max/2 (1 + cos(f pi (2r + t)/(T + 1)))`` over
  steps ``t = 1..T``; paper text, ``floor(m_t + U(0, d_var))`` with period ``T`` over
  ``t = 0..T-1``.
- Order-up-to rule: research code, store ``i`` is sent ``S_i - (x_i - d_i - b_i)`` (its
  inventory position nets the backlog, which the order covers), and orders beyond the
  warehouse stock are rationed from the stock *before* this step's finished production
  is added, each share rounded down (``policies.OrderUpToPolicy``; this is what puts the
  paper's Heur levels at its Beh. scores, 81 and 15); paper text,
  ``S_i - max(0, x_i - d_i - b_i)``, rationed from the full stock.
- Actions: research code, production and shipments are rounded to integers by the
  environment and the policies act in whole units; paper text, continuous.
- Backorder cost for 1W3S: 1 in the research code, 1.5 in the paper's table (1W10S: 1.5 in
  both).
- The low-level LP's store state (``env.SupplyChainSimulator.controller_stock``): research
  code, the most stock that can remain after the next step's sales, so the LP never
  leaves stock above capacity after sales (what that variant charges) and does not cap
  sales at the capacity; paper text, the stock after this step's sales.

Common to both:

- Parameters are the paper's appendix tables; 1W10S's demand noise, not in its table, is
  2 as for 1W3S. Initial stock is the code's (10 per 1W3S store, 5 per 1W10S store); the
  warehouse starts empty.
- Shipments beyond the warehouse stock are rationed proportionally, not processed in
  random order as in the code, so that rollouts are deterministic given the seed; the
  code's extra penalty of 6 per unit ordered beyond the stock is off by default
  (``unshippable_penalty``). Both these and capacity excess are counted as constraint
  violations in ``info``; negative actions are refused (``InputError``), production
  above capacity is cut and counted.
- Each step's demand is revealed before acting; with travel and production time 1,
  shipments and production are in stock at the next step. Longer delays are refused.
- Observations are node features (stock, the LP's store state, demand, backlog,
  capacity, storage cost, warehouse flag, production capacity, steps left, 10 steps of
  expected demand) and edge features (travel time, transport cost).
- The store goal is the desired inflow (the code's semantics), which is what makes the
  appendix's closed-form inverse "store goal = incoming flow".
- The LP is lexicographic as in the code (store-capacity excess first, then L1
  deviations), solved as one LP with a weight that provably gives the same solutions
  (``controller.CAPACITY_WEIGHT``); warehouse capacity is a hard row.
- MPC: a MILP over 10 steps (integer production and shipments) on the demand's expected
  value rounded to integers; MPC-Oracle: the same on the realised demand.
- Behaviour policies (``collect.behaviour_policy``): ``"heuristic"`` is order-up-to with
  the levels of the paper's Heur datasets (``collect.PAPER_HEURISTIC_LEVELS``),
  ``"heuristic_tuned"`` the grid-searched order-up-to policy.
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
