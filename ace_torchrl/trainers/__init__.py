"""Trainer hooks: the environment-change hook, and a replay hook for screened buffers."""

from ace_torchrl.trainers.hooks import EnvChangeHook
from ace_torchrl.trainers.replay import ScreenedReplayBufferTrainer

__all__ = ["EnvChangeHook", "ScreenedReplayBufferTrainer"]
