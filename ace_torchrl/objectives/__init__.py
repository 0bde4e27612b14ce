"""Adaptive Weighting: a LossModule around TorchRL's DDPGLoss, its weights and benchmark."""

from ace_torchrl.objectives.adaptive_weighting import AdaptiveWeightingLoss
from ace_torchrl.objectives.benchmark import (
    REWARD_KEYS,
    RewardBenchmark,
    TeamRewardBenchmarks,
    add_return_keys,
    episode_values,
)
from ace_torchrl.objectives.weights import (
    AW_MODES,
    AW_REWARDS,
    DEFAULT_AW_MODE,
    DEFAULT_AW_REWARD,
    MODE_BOUNDS,
    BenchmarkStats,
    adaptive_weights,
    weight_summary,
)

__all__ = [
    "AW_MODES",
    "AW_REWARDS",
    "DEFAULT_AW_MODE",
    "DEFAULT_AW_REWARD",
    "MODE_BOUNDS",
    "REWARD_KEYS",
    "AdaptiveWeightingLoss",
    "BenchmarkStats",
    "RewardBenchmark",
    "TeamRewardBenchmarks",
    "adaptive_weights",
    "add_return_keys",
    "episode_values",
    "weight_summary",
]
