"""A storage checkpointer that writes only the rows a buffer holds, through plain file writes.

TorchRL's :class:`~torchrl.data.replay_buffers.checkpointers.TensorStorageCheckpointer`
dumps a tensor storage by memory-mapping its *whole* capacity into the checkpoint
directory. For a 1e6-transition buffer that is filled to a third, a checkpoint then writes
three times the data it holds, and while the memory map is open its pages count in the
process's resident memory on top of the storage itself: a run's peak RSS is set by its
checkpoints. :class:`FilledRowsCheckpointer` writes the filled rows ``[0, len)`` of each
leaf with ordinary file writes (the page cache holds them, not the process) and reads them
back in chunks. It is a TorchRL storage checkpointer: pass it as the replay buffer's
``checkpointer=`` and ``rb.dumps`` / ``rb.loads`` use it.
Anything it does not handle (a storage with more than one batch dimension, a list storage,
a dtype numpy cannot write, non-tensor fields) goes through TorchRL's own checkpointer, and a directory written
by TorchRL's checkpointer loads as before.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, is_non_tensor, is_tensor_collection
from torchrl.data.replay_buffers.checkpointers import TensorStorageCheckpointer

__all__ = ["FilledRowsCheckpointer"]

META = "filled_rows.json"
_CHUNK_BYTES = 64 * 2**20  # rows are read back this many bytes at a time


def _has_non_tensor(data: Any) -> bool:
    """Whether a tensordict holds non-tensor data (``NonTensorData``) anywhere."""
    for value in data.values():
        if is_non_tensor(value) or (is_tensor_collection(value) and _has_non_tensor(value)):
            return True
    return False


def _numpy_dtype(dtype: torch.dtype) -> np.dtype | None:
    try:
        return torch.empty((), dtype=dtype).numpy().dtype
    except (TypeError, RuntimeError):  # bfloat16 and friends
        return None


class FilledRowsCheckpointer(TensorStorageCheckpointer):
    """Dump a tensor storage's filled rows only; load them back into the same storage.

    The format is one raw file per leaf (``<key path>.bin``) and ``filled_rows.json``
    (keys, dtypes, trailing shapes, the nested tensordicts' batch dims, the storage's
    length). A resumed buffer samples exactly
    what the dumped one held (``tests/test_checkpointing.py``). Such a directory loads only
    through this checkpointer: a buffer with TorchRL's default one stops at the missing
    ``storage_metadata.json`` (``FileNotFoundError``); give it ``checkpointer=
    FilledRowsCheckpointer()`` (or set ``rb.storage.checkpointer``) before ``rb.loads``.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=4,
        ...                             checkpointer=FilledRowsCheckpointer())
        >>> _ = rb.extend(TensorDict({"obs": torch.arange(10.0)}, [10]))
        >>> path = tempfile.mkdtemp()
        >>> rb.dumps(path)  # writes 10 rows, not 1000
        >>> rb2 = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=4,
        ...                              checkpointer=FilledRowsCheckpointer())
        >>> rb2.loads(path)
        >>> len(rb2), rb2.storage[9]["obs"].item()
        (10, 9.0)
    """

    def _handles(self, storage: Any) -> bool:
        data = getattr(storage, "_storage", None)
        if self._save_hooks or self._load_hooks or not is_tensor_collection(data):
            return False
        if getattr(storage, "ndim", 1) != 1 or _has_non_tensor(data):
            return False  # non-tensor fields (strings): TorchRL's checkpointer keeps them
        leaves = data.values(include_nested=True, leaves_only=True)
        return all(_numpy_dtype(t.dtype) is not None and not t.is_cuda for t in leaves)

    def dumps(self, storage: Any, path: str | Path) -> None:
        path = Path(path)
        if not getattr(storage, "initialized", False) or not self._handles(storage):
            return super().dumps(storage, path)
        path.mkdir(parents=True, exist_ok=True)
        length = int(storage._len)
        leaves = []
        for i, (key, tensor) in enumerate(
            storage._storage.items(include_nested=True, leaves_only=True)
        ):
            name = f"leaf{i}.bin"
            rows = tensor[:length].contiguous()  # a view: the storage is contiguous in rows
            with open(path / name, "wb") as f:
                rows.numpy().tofile(f)
            leaves.append(
                {
                    "key": list(key) if isinstance(key, tuple) else [key],
                    "file": name,
                    "dtype": str(tensor.dtype).removeprefix("torch."),
                    "shape": list(tensor.shape[1:]),
                }
            )
        nested = [  # a nested tensordict's own batch dims (an agent dim) come back with it
            {"key": list(key) if isinstance(key, tuple) else [key], "batch": list(td.shape[1:])}
            for key, td in storage._storage.items(include_nested=True)
            if is_tensor_collection(td)
        ]
        meta = {
            "len": length,
            "capacity": int(storage._storage.shape[0]),
            "leaves": leaves,
            "nested": nested,
        }
        (path / META).write_text(json.dumps(meta))

    def loads(self, storage: Any, path: str | Path) -> None:
        path = Path(path)
        if not (path / META).exists():
            return super().loads(storage, path)  # TorchRL's own format
        meta = json.loads((path / META).read_text())
        length = meta["len"]
        if length > storage.max_size:
            raise ValueError(
                f"FilledRowsCheckpointer: {path} holds {length} rows (a storage of capacity "
                f"{meta['capacity']}), more than this storage's max_size={storage.max_size}"
            )
        if not storage.initialized:
            if not length:
                storage._len = 0
                return
            first = TensorDict(batch_size=[])
            for sub in sorted(meta.get("nested", []), key=lambda n: len(n["key"])):
                first.set(tuple(sub["key"]), TensorDict(batch_size=sub["batch"]))
            for leaf in meta["leaves"]:
                first.set(tuple(leaf["key"]), torch.from_numpy(self._read(path, leaf, 0, 1))[0])
            storage._init(first)
        for leaf in meta["leaves"]:
            dest = storage._storage.get(tuple(leaf["key"]))
            row_bytes = max(1, dest[0].numel() * dest.element_size())
            step = max(1, _CHUNK_BYTES // row_bytes)
            for start in range(0, length, step):
                stop = min(length, start + step)
                chunk = self._read(path, leaf, start, stop)
                dest[start:stop].copy_(torch.from_numpy(chunk))
        storage._len = length

    @staticmethod
    def _read(path: Path, leaf: dict[str, Any], start: int, stop: int) -> np.ndarray:
        dtype = _numpy_dtype(getattr(torch, leaf["dtype"]))
        shape = tuple(leaf["shape"])
        per_row = int(np.prod(shape, dtype=np.int64)) if shape else 1
        data = np.fromfile(
            path / leaf["file"],
            dtype=dtype,
            count=(stop - start) * per_row,
            offset=start * per_row * dtype.itemsize,
        )
        return data.reshape((stop - start, *shape))
