"""Dynamic vehicle routing: rebalancing a mobility-on-demand fleet (the paper's Section 5.3).

- ``scenario``: the NYC Brooklyn and Shenzhen downtown west scenario files (shipped in
  ``data/`` with their MIT licence) aggregated to decision steps, the city settings (the
  paper's: 4-minute steps in NYC, 3 in Shenzhen), and any other city's file by path
  (``load_scenario(path=..., name=..., hour=...)``, ``register_city``); every function
  taking a city takes a name, a ``CitySettings`` or a ``Scenario``;
- ``env``: the simulator (gymnasium API), action = rebalancing flows on the edges;
- ``controller``: the rebalancing LP declared as an ``oo.ImplicitPolicy`` (inverse
  ``"dual_lp"``), solved through ``ohio_opt.solvers`` (OR-Tools min-cost flow);
- ``policies``: the behaviour policies INF, DTV, PROP, DISP and the MPC oracle;
- ``collect``: episodes, datasets (``oo.Trajectories``), relabelling, normalised scores
  (by the 6-step receding-horizon oracle, the paper's normaliser, by default).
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
    DTV_REQUESTS,
    DTV_WINDOW_MINUTES,
    INF,
    INF_SETTINGS,
    ORACLE_HORIZON,
    POLICIES,
    PROP,
    Oracle,
    make_policy,
    planning_lp,
)
from .scenario import CITIES, CitySettings, Scenario, city_name, load_scenario, register_city

__all__ = [
    "CITIES",
    "CitySettings",
    "Scenario",
    "load_scenario",
    "register_city",
    "city_name",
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
    "ORACLE_HORIZON",
    "DTV_REQUESTS",
    "DTV_WINDOW_MINUTES",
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
