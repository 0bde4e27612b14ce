"""Experience Screening (a change-point-aware TorchRL sampler and buffer) and row packing."""

from ace_torchrl.data.packing import PackTransitions
from ace_torchrl.data.screened_buffer import ScreenedReplayBuffer
from ace_torchrl.data.screening import ChangePointSampler, WindowTooSmallError

__all__ = ["ChangePointSampler", "PackTransitions", "ScreenedReplayBuffer", "WindowTooSmallError"]
