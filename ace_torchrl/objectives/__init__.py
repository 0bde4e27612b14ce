"""Adaptive Weighting: a LossModule around TorchRL's DDPGLoss, and its reward benchmark."""

from ace_torchrl.objectives.adaptive_weighting import (
    AW_MODES,
    DEFAULT_AW_MODE,
    AdaptiveWeightingLoss,
    RewardBenchmark,
    TeamRewardBenchmarks,
    adaptive_weights,
)

__all__ = [
    "AW_MODES",
    "DEFAULT_AW_MODE",
    "AdaptiveWeightingLoss",
    "RewardBenchmark",
    "TeamRewardBenchmarks",
    "adaptive_weights",
]
