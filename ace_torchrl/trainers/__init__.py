"""Trainer hooks: the environment-change hook."""

from ace_torchrl.trainers.hooks import EnvChangeHook

__all__ = ["EnvChangeHook"]
