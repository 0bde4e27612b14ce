"""Store each transition as one flat row: one gather per minibatch instead of one per key.

A replay buffer samples by indexing every leaf of its storage; a MADDPG transition has about
ten leaves, and at batch 1024 those gathers cost ~1 ms per update. :class:`PackTransitions`
is a TorchRL replay-buffer transform: ``extend`` packs every leaf into one float32 row
(``inv``), ``sample`` unpacks the gathered rows back into the original keys, shapes and
dtypes as views (``forward``). The buffer, its sampler and its state mechanisms are
untouched.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

__all__ = ["PackTransitions"]


class PackTransitions(Transform):
    """Pack a tensordict's leaves into ``packed_key`` (float32) and back.

    The layout (keys, trailing shapes, dtypes) is learned from the first ``extend`` and kept
    in the transform's state (``state_dict``), so a buffer restored with ``loads`` or
    ``load_state_dict`` unpacks correctly. Integer and boolean leaves round-trip exactly
    while they fit float32's 24-bit mantissa (flags, phases, step counts).

    Args:
        packed_key: where the packed row lives in the storage.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4,
        ...                             transform=PackTransitions())
        >>> data = TensorDict({"obs": torch.randn(6, 3, 2),
        ...                    "next": {"done": torch.zeros(6, 1, dtype=torch.bool)}}, [6])
        >>> _ = rb.extend(data)
        >>> sorted(rb.storage._storage.keys())  # the writer adds its index
        ['index', 'packed']
        >>> sample = rb.sample()
        >>> sample["obs"].shape, sample["next", "done"].dtype
        (torch.Size([4, 3, 2]), torch.bool)
    """

    def __init__(self, packed_key: NestedKey = "packed") -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.packed_key = packed_key
        self._layout: list[tuple[NestedKey, tuple[int, ...], torch.dtype]] | None = None

    def _learn(self, td: TensorDictBase) -> None:
        ndim = td.batch_dims
        self._layout = [
            (key, tuple(value.shape[ndim:]), value.dtype)
            for key, value in td.items(include_nested=True, leaves_only=True)
        ]

    @property
    def width(self) -> int:
        """Floats per packed row (0 before the first ``extend``)."""
        return sum(math.prod(shape) for _, shape, _ in self._layout or [])

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._layout is None:
            self._learn(tensordict)
        lead = tensordict.batch_size
        parts = []
        for key, shape, _ in self._layout:
            value = tensordict.get(key)
            if tuple(value.shape[len(lead) :]) != shape:
                raise ValueError(
                    f"PackTransitions: {key!r} has shape {tuple(value.shape)}, the layout says {shape}"
                )
            parts.append(value.reshape(*lead, -1).to(torch.float32))
        packed = torch.cat(parts, dim=-1)
        return TensorDict({self.packed_key: packed}, batch_size=lead, device=tensordict.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        packed = tensordict.get(self.packed_key)
        lead = packed.shape[:-1]
        out = tensordict.exclude(self.packed_key)
        start = 0
        for key, shape, dtype in self._layout:
            size = math.prod(shape)
            value = packed[..., start : start + size].reshape(*lead, *shape)
            if dtype == torch.bool:
                value = value > 0.5
            elif dtype != torch.float32:
                value = value.to(dtype)
            out.set(key, value)
            start += size
        return out

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def get_extra_state(self) -> dict[str, Any]:
        return {"layout": self._layout, "packed_key": self.packed_key}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self._layout = state["layout"]
        self.packed_key = state["packed_key"]
