"""The experiment layer: the MADDPG co-evolution runner, the methods, the CLI.

Everything here only *uses* the components (:mod:`ace_torchrl.envs`, :mod:`ace_torchrl.data`,
:mod:`ace_torchrl.objectives`, :mod:`ace_torchrl.modules`, :mod:`ace_torchrl.trainers`).
"""

from ace_torchrl.experiments.config import ConfigError, TrainConfig, validate
from ace_torchrl.experiments.maddpg import MADDPG
from ace_torchrl.experiments.methods import METHODS, Method, get_method, register
from ace_torchrl.experiments.overrides import parse_overrides
from ace_torchrl.experiments.runner import Run, RunResult, evaluate, train

__all__ = [
    "MADDPG",
    "METHODS",
    "ConfigError",
    "Method",
    "Run",
    "RunResult",
    "TrainConfig",
    "evaluate",
    "get_method",
    "parse_overrides",
    "register",
    "train",
    "validate",
]
