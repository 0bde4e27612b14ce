"""Vectorised MADDPG networks for all agents of all teams (the joint layout)."""

from ace_torchrl.modules.joint import (
    JOINT,
    JointActor,
    JointLayout,
    JointPolicy,
    StackedMLP,
)
from ace_torchrl.modules.joint_critic import JointCritic
from ace_torchrl.modules.joint_loss import JointDDPGLoss, JointSoftUpdate

__all__ = [
    "JOINT",
    "JointActor",
    "JointCritic",
    "JointDDPGLoss",
    "JointLayout",
    "JointPolicy",
    "JointSoftUpdate",
    "StackedMLP",
]
