"""Experience Screening (a change-point-aware TorchRL sampler and buffer), row packing and a
compact storage checkpointer, and a storage that gathers sampled rows faster."""

from ace_torchrl.data.checkpointing import FilledRowsCheckpointer
from ace_torchrl.data.packing import PackTransitions
from ace_torchrl.data.screened_buffer import ScreenedReplayBuffer
from ace_torchrl.data.screening import ChangePointSampler, WindowTooSmallError
from ace_torchrl.data.storage import RowGatherStorage

__all__ = [
    "ChangePointSampler",
    "FilledRowsCheckpointer",
    "PackTransitions",
    "RowGatherStorage",
    "ScreenedReplayBuffer",
    "WindowTooSmallError",
]
