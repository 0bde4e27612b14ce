"""A :class:`~torchrl.data.LazyTensorStorage` that gathers sampled rows with ``index_select``.

A replay buffer's sample is a gather of random rows: ``storage[index]`` with a 1-D index
tensor, which PyTorch runs as advanced indexing (``aten::index``). For the wide rows a
packed buffer holds (:class:`~ace_torchrl.data.PackTransitions`: one ``[capacity, 308]``
float tensor at paper scale) that kernel is 2.6x slower on CPU than ``index_select`` on
dim 0, which copies whole rows: 2.83 against 1.10 ms for 8,192 rows of a 200,000-row
storage (this 2-core VM, 2026-12-21). :class:`RowGatherStorage` takes the ``index_select``
path for exactly that case and TorchRL's own ``get`` for every other index.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, is_tensor_collection
from torchrl.data import LazyTensorStorage

__all__ = ["RowGatherStorage"]


class RowGatherStorage(LazyTensorStorage):
    """``LazyTensorStorage`` whose ``get`` of a 1-D index tensor is one ``index_select``
    per leaf: the same rows, in the same order, as ``storage[index]``.

    Everything else (construction, writing, ``state_dict``, checkpointers, other indices:
    ints, slices, tuples, negative entries, storages with more than one batch dimension or
    non-tensor leaves) is TorchRL's ``LazyTensorStorage``. Nested tensordicts keep their
    own batch dimensions, as in ``storage[index]``. An index at or past the filled
    length raises, as TorchRL's does.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=RowGatherStorage(100), batch_size=4)
        >>> _ = rb.extend(TensorDict({"obs": torch.arange(10.0).unsqueeze(-1)}, [10]))
        >>> rb.storage.get(torch.tensor([3, 1]))["obs"].squeeze(-1)
        tensor([3., 1.])
    """

    def get(self, index: Any) -> Any:
        storage = self._storage
        if (
            isinstance(index, torch.Tensor)
            and index.dim() == 1
            and index.dtype in (torch.int64, torch.int32)
            and self.initialized
            and is_tensor_collection(storage)
            and storage.batch_dims == 1
            and not bool((index < 0).any())
        ):
            leaves = list(storage.values(True, True))
            if leaves and all(type(t) is torch.Tensor for t in leaves):
                if not self._is_full:  # the filled rows only, as TorchRL's get
                    storage = storage[: self._len_along_dim0]
                index = index.to(storage.device) if storage.device is not None else index
                if all(type(t) is torch.Tensor for t in storage.values()):
                    return storage.apply(
                        lambda t: t.index_select(0, index),
                        batch_size=index.shape,
                        call_on_nested=False,
                    )
                if all(
                    type(t) is TensorDict for t in storage.values(True) if is_tensor_collection(t)
                ):
                    return _gather(storage, index)
        return super().get(index)


def _gather(td: TensorDict, index: torch.Tensor) -> TensorDict:
    """``td[index]`` by ``index_select``, each nested tensordict keeping its own batch
    dimensions after the first (``apply(batch_size=...)`` would give them the root's)."""
    out = {
        key: _gather(value, index) if is_tensor_collection(value) else value.index_select(0, index)
        for key, value in td.items()
    }
    return TensorDict(out, batch_size=(*index.shape, *td.batch_size[1:]), device=td.device)
