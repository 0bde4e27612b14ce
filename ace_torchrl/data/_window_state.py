"""The window's state, between processes and across checkpoints: a mixin of
:class:`~ace_torchrl.data.ChangePointSampler`.

The sampler's write and sample paths live in :mod:`ace_torchrl.data.screening`; this module
holds what moves the window elsewhere: TorchRL's ``state_dict``/``dumps``/``loads``, pickling
(a copy gets its own state vector; a copy handed to another process refuses writes unless the
window is shared) and :meth:`share_memory_`.

A window moves into shared memory by itself when a process is started from this one (a fork,
or a spawn that pickles the sampler), if the sampler has seen its storage and that storage's
content is shared too (memory-mapped, or in shared memory: TorchRL's ``_fork_safe()``).
TorchRL's ``ReplayBuffer.share()`` never reaches the sampler, so this is the only moment a plain
buffer's window can be shared; a window over a private storage stays private, and the other
process's writes are refused rather than recorded for data this process never gets. A window
shared on request (``ScreenedReplayBuffer(shared=True)``, ``share()``,
``sampler.share_memory_()``) takes its storage's content into shared memory at the fork
instead, and a process whose copy of the content is still private is refused.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import weakref
from collections import OrderedDict
from multiprocessing.context import get_spawning_popen
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict, is_tensor_collection
from torch.utils._pytree import tree_leaves

if TYPE_CHECKING:
    from ace_torchrl.data.screening import ChangePointSampler

# the state vector: screening flag, window size, changes so far, first slot of a run (-1: none)
_SCREENING, _SIZE, _CHANGES, _RUN = range(4)


def _new_meta(values: list[int] | tuple[int, ...] = (0, 0, 0, -1)) -> Any:
    """The state vector, in memory that forked and spawned processes share (as TorchRL's
    storages keep their length in a ``multiprocessing.Value``)."""
    meta = multiprocessing.RawArray("q", 4)
    np.frombuffer(meta, dtype=np.int64)[:] = values
    return meta


# every live sampler of this process, so that a fork can share their windows first
_LIVE: weakref.WeakSet[WindowState] = weakref.WeakSet()


def _share_before_fork() -> None:
    """``os.register_at_fork(before=...)``: share each window that a child could write to."""
    for sampler in list(_LIVE):
        with contextlib.suppress(Exception):  # a fork must go on; the child then refuses writes
            sampler._share_for_child()


os.register_at_fork(before=_share_before_fork)


def _private_leaves(storage: Any) -> list[torch.Tensor]:
    """The tensor storage's CPU leaves that another process would not see written: neither in
    shared memory nor memory-mapped."""
    content = storage._storage
    leaves = content.values(True, True) if is_tensor_collection(content) else tree_leaves(content)
    return [
        x
        for x in leaves
        if isinstance(x, torch.Tensor)
        and x.device.type == "cpu"
        and not x.is_shared()
        and not isinstance(x, MemoryMappedTensor)
    ]


def _content_shared(storage: Any) -> bool:
    """Whether another process sees this tensor storage's writes: TorchRL's ``_fork_safe()``
    where it has one (0.15), else the same test: every CPU leaf memory-mapped or shared."""
    if getattr(storage, "_compilable", False):
        return False  # its length and content stay private to each process (TorchRL 0.15)
    fork_safe = getattr(storage, "_fork_safe", None)
    if fork_safe is not None:
        return bool(fork_safe())
    return not _private_leaves(storage)


def _share_content(storage: Any) -> None:
    """Put a tensor storage's CPU content into shared memory, so that a forked process's
    writes reach this one: TorchRL's ``_share_memory_()`` where it has one (0.15), else the
    same by hand."""
    share = getattr(storage, "_share_memory_", None)
    if share is not None:
        share()
        return
    for x in _private_leaves(storage):
        x.share_memory_()


class WindowState:
    """State, pickling and sharing of a :class:`~ace_torchrl.data.ChangePointSampler`'s window
    (the attributes ``_window``, ``_member``, ``_m``, ``_meta``, ``_capacity``, ``_min_window``,
    ``_shared`` and ``_owner_pid`` it sets up)."""

    def share_memory_(self) -> ChangePointSampler:
        """Move the window into shared memory, so that other processes' writes extend it.

        Call it before the processes start (``ScreenedReplayBuffer.share()`` does). The window
        is allocated at its full size, so the capacity must be known.

        Raises:
            ValueError: the capacity is not known yet, or the storage is unbounded.
        """
        if self._shared:
            return self
        if os.getpid() != self._owner_pid:
            raise RuntimeError(
                "ChangePointSampler.share_memory_() must be called in the process that owns the "
                "window, before the other processes start"
            )
        if self._capacity is None or self._capacity >= 2**31:
            raise ValueError(
                f"ChangePointSampler.share_memory_() needs a bounded capacity to allocate the "
                f"shared window, got capacity={self._capacity}: pass capacity= to the sampler or "
                "give the storage a max_size"
            )
        window = torch.empty(self._capacity, dtype=torch.long)
        member = torch.zeros(self._capacity, dtype=torch.bool)
        n, k = self.window_size, min(self._member.numel(), self._capacity)
        window[:n] = self._window[:n]
        member[:k] = self._member[:k]
        self._window, self._member = window.share_memory_(), member.share_memory_()
        self._shared = True
        return self

    def _share_for_child(self, *, spawn: bool = False) -> None:
        """Share the window before another process gets a copy, if this process owns it and
        the storage it last saw is one whose content the other process shares (a spawn's
        pickling puts an initialized tensor storage into shared memory by itself). Otherwise
        the copy refuses writes while screening."""
        if os.getpid() != self._owner_pid or self._capacity is None:
            return
        storage = self._seen_tensor_storage()
        if storage is None or self._capacity >= 2**31:
            return  # none yet, or not a tensor storage (a ListStorage cannot be shared)
        if getattr(storage, "_compilable", False):
            return  # a compilable storage's writes stay in the process that makes them
        if self._shared:  # asked for (shared=True, share()): a forked writer's data must arrive
            if not spawn and not _content_shared(storage):
                _share_content(storage)
        elif spawn or _content_shared(storage):
            self.share_memory_()

    def _seen_tensor_storage(self) -> Any:
        """The storage this sampler last saw, if it is an initialized tensor storage."""
        storage = self._storage_ref() if self._storage_ref is not None else None
        if storage is None or not getattr(storage, "initialized", False):
            return None
        return storage if getattr(storage, "_storage", None) is not None else None

    def _check_process(self, action: str = "write") -> None:
        """While screening, refuse a write (or draw) that this process's window copy would get
        wrong, or that would put slots in a shared window whose data stays in this process."""
        if os.getpid() == self._owner_pid:
            return
        if self._shared:
            storage = self._seen_tensor_storage()
            if storage is not None and not _content_shared(storage):
                raise RuntimeError(
                    f"ChangePointSampler: a {action} from process {os.getpid()} while "
                    "screening, into a window shared with the owner process, but this "
                    "process's copy of the storage's content is private: the owner would "
                    "screen slots whose data it never gets. The content was not in shared "
                    "memory when this process started: fill the storage in the owner first (it "
                    "is then moved there at the fork, unless that failed, e.g. a full "
                    "/dev/shm), or use shared_init=True or a memory-mapped storage."
                )
            return
        raise RuntimeError(
            f"ChangePointSampler: a {action} from process {os.getpid()} while screening, but "
            "the window lives in the owner process's private memory, so this process cannot "
            "follow it (the sampler had not seen a storage whose content is shared when the "
            "process started). Share the buffer before starting the processes ("
            "ScreenedReplayBuffer(shared=True) or rb.share(), or sampler.share_memory_() "
            "for a plain buffer, whose storage must be shared too: shared_init=True or a "
            "memory-mapped storage)."
        )

    def state_dict(self) -> dict[str, Any]:
        n = self.window_size
        return OrderedDict(
            screening=self.screening,
            since_change=n,
            window=self._window[:n].clone(),
            num_changes=self.num_changes,
            capacity=-1 if self._capacity is None else self._capacity,
            min_window=-1 if self._min_window is None else self._min_window,
        )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; an empty dict (a ``RandomSampler``'s) means no change yet.

        Raises:
            ValueError: the saved capacity differs from this sampler's.
        """
        capacity = int(state_dict.get("capacity", -1))
        if capacity > 0 and self._capacity is not None and capacity != self._capacity:
            raise ValueError(
                f"ChangePointSampler.load_state_dict: the state was saved with capacity="
                f"{capacity}, this sampler has capacity={self._capacity}"
            )
        min_window = int(state_dict.get("min_window", -1))
        if min_window > 0:
            self._min_window = min_window
        window = torch.as_tensor(state_dict.get("window", ())).to("cpu", torch.long).reshape(-1)
        window = _first_occurrences(window[window >= 0])
        self._end_screening()
        if capacity > 0 and self._capacity is None:
            self._capacity, self._capacity_learned = capacity, True
        self._m[_CHANGES] = int(state_dict.get("num_changes", 0))
        if bool(state_dict.get("screening", False)):
            changes = self.num_changes
            self.mark_change()
            self._m[_CHANGES] = changes
            if window.numel():
                self._add_slots(window, int(window.max()))

    def dumps(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {k: torch.as_tensor(v) for k, v in self.state_dict().items()}
        TensorDict(state, batch_size=[]).memmap(path)

    def loads(self, path: str | Path) -> None:
        path = Path(path)
        if not (path / "meta.json").exists():  # e.g. RandomSampler.dumps writes nothing
            self.load_state_dict({})
            return
        self.load_state_dict(TensorDict.load_memmap(path).to_dict())

    def __getstate__(self) -> dict[str, Any]:
        if get_spawning_popen() is not None:  # pickled for a process being started
            self._share_for_child(spawn=True)
        state = super().__getstate__()
        state["_storage_ref"] = None  # a weak reference: not picklable
        del state["_m"]  # a numpy view: rebuilt from _meta
        if get_spawning_popen() is None:  # a copy (pickle, deepcopy): its own state vector,
            state["_meta"] = self._m.tolist()  # and its window comes back private
            state["_shared"] = False
        elif not self._shared:
            state["_owner_pid"] = -1  # a copy for another process: it must not take writes
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if isinstance(state["_meta"], list):
            state["_meta"] = _new_meta(state["_meta"])
        if get_spawning_popen() is None and state["_owner_pid"] != -1 and not state["_shared"]:
            state["_owner_pid"] = os.getpid()  # an unpickled copy (deepcopy, checkpoint)
        state["_seen_storage"], state["_storage_ref"] = 0, None
        self.__dict__.update(state)
        self._views()
        _LIVE.add(self)


def _first_occurrences(index: torch.Tensor) -> torch.Tensor:
    """``index`` without repeats, each slot at its first position."""
    if index.numel() < 2:
        return index
    uniq, inverse = torch.unique(index, return_inverse=True)
    if uniq.numel() == index.numel():
        return index
    first = torch.full((uniq.numel(),), index.numel(), dtype=torch.long)
    first.scatter_reduce_(0, inverse, torch.arange(index.numel()), reduce="amin")
    return index[first.sort().values]


def _never_fits(name: str, required: int, capacity: int) -> str:
    """Screening ends once every slot has been rewritten, so a window holds at most
    ``capacity - 1`` transitions: a requirement of ``capacity`` or more is never met, and
    screening would only skip updates until it ended."""
    return (
        f"ChangePointSampler: {name}={required} is not less than the storage's capacity "
        f"{capacity}: a post-change window holds at most {capacity - 1} transitions (screening "
        f"ends once every slot is rewritten), so screening can never serve a batch; use a "
        f"min_window (and batch size) under {capacity}"
    )
