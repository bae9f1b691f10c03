"""Dynamic vehicle routing: rebalancing a mobility-on-demand fleet (the paper's Section 5.3).

- ``scenario``: the NYC Brooklyn and Shenzhen downtown west scenario files (shipped in
  ``data/`` with their MIT licence) aggregated to decision steps, and the city settings;
- ``env``: the simulator (gymnasium API), action = rebalancing flows on the edges;
- ``controller``: the rebalancing LP declared as an ``oo.ImplicitPolicy`` (inverse
  ``"dual_lp"``), solved through ``ohio_opt.solvers`` (OR-Tools min-cost flow);
- ``policies``: the behaviour policies INF, DTV, PROP, DISP and the MPC oracle;
- ``collect``: episodes, datasets (``oo.Trajectories``), relabelling, normalised scores.
- ``agents`` (imports torch, so not imported here): the OHIO and E2E agents of Table 4,
  trained offline with ``ohio_opt.rl`` and deployed through the LP or directly.
"""

from .collect import (
    EpisodeStats,
    collect,
    controller_state,
    evaluate_policy,
    goal_fractions,
    idle_from_observations,
    node_features,
    relabel_dataset,
    run_episode,
)
from .controller import (
    GoalController,
    RebalancingLP,
    apportion,
    closed_form_goals,
    rebalancing_policy,
)
from .env import N_FEATURES, VehicleRoutingEnv, match_requests
from .policies import (
    DISP,
    DTV,
    INF,
    INF_SETTINGS,
    POLICIES,
    PROP,
    Oracle,
    make_policy,
    planning_lp,
)
from .scenario import CITIES, CitySettings, Scenario, load_scenario

__all__ = [
    "CITIES",
    "CitySettings",
    "Scenario",
    "load_scenario",
    "VehicleRoutingEnv",
    "match_requests",
    "N_FEATURES",
    "rebalancing_policy",
    "RebalancingLP",
    "GoalController",
    "closed_form_goals",
    "apportion",
    "PROP",
    "DISP",
    "INF",
    "DTV",
    "Oracle",
    "planning_lp",
    "make_policy",
    "POLICIES",
    "INF_SETTINGS",
    "EpisodeStats",
    "run_episode",
    "evaluate_policy",
    "collect",
    "controller_state",
    "goal_fractions",
    "node_features",
    "idle_from_observations",
    "relabel_dataset",
]
