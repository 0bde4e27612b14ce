"""Experience Screening (a change-point-aware TorchRL sampler and buffer) and row packing."""

from ace_torchrl.data.packing import PackTransitions
from ace_torchrl.data.screening import ChangePointSampler, ScreenedReplayBuffer, WindowTooSmallError

__all__ = ["ChangePointSampler", "PackTransitions", "ScreenedReplayBuffer", "WindowTooSmallError"]
