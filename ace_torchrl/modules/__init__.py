"""Vectorised MADDPG networks for all agents of all teams (the joint layout)."""

from ace_torchrl.modules.joint import (
    JOINT,
    JointActor,
    JointCritic,
    JointLayout,
    JointPolicy,
    StackedMLP,
)

__all__ = ["JOINT", "JointActor", "JointCritic", "JointLayout", "JointPolicy", "StackedMLP"]
