"""Experience Screening: a change-point-aware TorchRL sampler and replay buffer."""

from ace_torchrl.data.screening import ChangePointSampler, ScreenedReplayBuffer, WindowTooSmallError

__all__ = ["ChangePointSampler", "ScreenedReplayBuffer", "WindowTooSmallError"]
