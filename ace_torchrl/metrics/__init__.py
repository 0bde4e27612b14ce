"""The paper's metrics as pure functions, and their online counterparts."""

from ace_torchrl.metrics.aggregate import (
    iqm,
    kaplan_meier,
    mean_ci,
    paired_difference,
    probability_of_improvement,
)
from ace_torchrl.metrics.change_detection import PageHinkley, match_detections
from ace_torchrl.metrics.steady_state import (
    OnlineSteadyState,
    SteadyState,
    efficiency_growth_rate,
    local_optimum_degree,
    reward_growth_rate,
    smooth,
    steady_state,
    trapped,
)

__all__ = [
    "OnlineSteadyState",
    "PageHinkley",
    "SteadyState",
    "efficiency_growth_rate",
    "iqm",
    "kaplan_meier",
    "local_optimum_degree",
    "match_detections",
    "mean_ci",
    "paired_difference",
    "probability_of_improvement",
    "reward_growth_rate",
    "smooth",
    "steady_state",
    "trapped",
]
