"""Experience Screening (ES, the paper's section 3.1) as a TorchRL sampler.

After an environment change, minibatches come only from experience collected since the change
(the paper's temporary buffer D'), until the main buffer D has been overwritten by it; then
sampling is uniform over D again. :class:`ChangePointSampler` does this inside any TorchRL
replay buffer; :class:`~ace_torchrl.data.ScreenedReplayBuffer` is a ``TensorDictReplayBuffer``
that uses it and also follows what a bare sampler cannot see (prefetched batches, ``rb[i] =``
writes, sharing between processes).

Design note: the sampler learns which slots are "new" from :meth:`Sampler.extend`, which the
buffer calls with exactly the storage indices its writer just wrote (``-1`` or ``None`` for
items the writer rejected). The *window* is the set of distinct slots written since the change,
kept twice: as a membership mask (so a slot rewritten inside the window counts once) and, in
first-write order, as a flat index array to draw from. With TorchRL's circular writer the window
is one contiguous run of slots, possibly wrapping around the storage's end: the sampler notices
and draws with a single ``randint`` over that run (plus one ``remainder`` once it wraps),
otherwise with one ``randint`` and one gather. There is never a scan over the storage. Screening
ends once every slot of the storage has been written since the change (for the circular writer:
``capacity`` transitions later).

The whole state is a handful of tensors, so it can be moved into shared memory
(:meth:`ChangePointSampler.share_memory_`): then writers in other processes extend the same
window. A window is shared by itself when a process is forked or spawned from its owner, once
the sampler has seen a storage whose content that process shares. A window that is not shared
refuses writes from another process rather than miss them.
"""

from __future__ import annotations

import os
import warnings
import weakref
from typing import Any

import numpy as np
import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from ace_torchrl.data._window_state import (
    _CHANGES,
    _LIVE,
    _RUN,
    _SCREENING,
    _SIZE,
    WindowState,
    _first_occurrences,
    _never_fits,
    _new_meta,
)

__all__ = ["ChangePointSampler", "WindowTooSmallError"]

_EMPTY_STORAGE_ERROR = "Cannot sample from an empty storage."
# window arrays of an unbounded storage (ListStorage() has max_size 2**63 - 1) grow from here
_EAGER_ALLOC_LIMIT = 2**22


class WindowTooSmallError(RuntimeError):
    """Raised by a screened ``sample()`` while the post-change window is below ``min_window``."""


def _check_positive(value: int | None, name: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an int >= 1 or None, got {value!r}")
    return int(value)


def _storage_name(storage: Storage) -> str:
    return f"{type(storage).__name__}(max_size={storage.max_size}, ndim={storage.ndim})"


class ChangePointSampler(WindowState, Sampler):
    """Uniform sampling that, after :meth:`mark_change`, draws only post-change transitions.

    * Before any change, and after screening ends: uniform with replacement over the storage
      (exactly :class:`~torchrl.data.RandomSampler`, same draws for the same generator).
    * After :meth:`mark_change` (*screening*): uniform with replacement over the distinct slots
      written since the call (the paper's D'). Items the writer rejects (index ``-1`` or
      ``None``, e.g. :class:`~torchrl.data.TensorDictMaxValueWriter`) are not in the window; a
      slot rewritten inside the window counts once. A new :meth:`mark_change` restarts the
      window, also during screening.
    * Screening ends by itself once every slot of the storage has been written since the change.
    * While the window holds fewer than ``min_window`` transitions, :meth:`can_sample` is
      ``False`` and :meth:`sample` raises :class:`WindowTooSmallError`, so a training loop
      can skip its updates until enough new experience has arrived.

    Like TorchRL's :class:`~torchrl.data.RandomSampler`, ``sample()`` adds no info by default,
    so batches carry exactly the keys a ``RandomSampler`` batch carries. With ``screened_key``
    set, the info holds a fresh per-item boolean tensor under that key, ``True`` where the item
    came from the window; a :class:`~torchrl.data.TensorDictReplayBuffer` writes it into the
    batch, a :class:`~torchrl.data.ReplayBuffer` returns it with ``sample(return_info=True)``.

    Only storages with ``ndim=1`` can be screened (one transition per slot): a storage with more
    dimensions samples uniformly, and :meth:`mark_change` refuses it (before anything is
    written). In a plain TorchRL buffer the sampler sees the storage at the first
    ``sample``/``can_sample``; pass ``storage=`` to :meth:`mark_change` to check it there.
    :class:`~ace_torchrl.data.ScreenedReplayBuffer` does all of this, and also drops prefetched
    batches at a change, follows ``rb[i] = ...`` writes and shares the window with the buffer.

    Writes from other processes enter a window in shared memory (:meth:`share_memory_`); a
    private window refuses them with a ``RuntimeError`` while screening. A plain TorchRL buffer
    writes before it tells its sampler, so the refused rows are in the storage by then (a shared
    storage's length and cursor have moved) but never in the window: screened draws never
    serve them, and after screening they are drawn like any other row.

    Args:
        capacity: the storage's capacity; default: read from the storage when the sampler first
            sees it. A value that differs from the storage's ``max_size`` is refused then.

    Keyword Args:
        min_window: smallest window that may be sampled from; default the requested batch
            size of each call (DESIGN.md 2.4), at most the buffer's ``batch_size`` in a
            ``ScreenedReplayBuffer``. Give it in a plain buffer that is a
            ``ReplayBufferEnsemble`` member: the ensemble draws several sub-batches from one
            member in one call.
        screened_key: if set, ``sample()`` reports under this key, per item, whether it came
            from the post-change window (default ``None``: no extra info, as ``RandomSampler``).

    Raises:
        ValueError: ``capacity`` or ``min_window`` is not an int >= 1, or ``min_window`` is not
            less than the storage's capacity (given, or read from the storage): a window holds
            at most ``capacity - 1`` transitions, since screening ends once every slot has been
            rewritten. A batch size that large (``min_window``'s default) is warned of instead,
            at the first screened draw: before a change such a buffer works as TorchRL's.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(100), sampler=ChangePointSampler(), batch_size=8
        ... )
        >>> _ = rb.extend(TensorDict({"phase": torch.zeros(60)}, [60]))
        >>> rb.sampler.mark_change(storage=rb.storage)
        >>> rb.sampler.can_sample(rb.storage, 8)  # the window is still empty
        False
        >>> _ = rb.extend(TensorDict({"phase": torch.ones(10)}, [10]))
        >>> batch = rb.sample()
        >>> bool((batch["phase"] == 1).all()), sorted(batch.keys())
        (True, ['index', 'phase'])
        >>> rb.sampler.window_size
        10

        Opting in to the per-item flag:

        >>> from torchrl.data import ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=4,
        ...                   sampler=ChangePointSampler(screened_key="screened", min_window=1))
        >>> _ = rb.extend(torch.zeros(10))
        >>> rb.sampler.mark_change(storage=rb.storage)
        >>> _ = rb.extend(torch.ones(2))
        >>> data, info = rb.sample(return_info=True)
        >>> data.tolist(), info["screened"].tolist()
        ([1.0, 1.0, 1.0, 1.0], [True, True, True, True])
    """

    requires_shared_state = True
    # with min_window=None, the most a draw waits for (ScreenedReplayBuffer's batch_size): not
    # in the state, so a buffer that loads this sampler's state keeps its own
    _default_min_window: int | None = None
    _warned_fit = False  # a batch the window can never hold: warned of once (see _required)

    def __init__(
        self,
        capacity: int | None = None,
        *,
        min_window: int | None = None,
        screened_key: NestedKey | None = None,
    ) -> None:
        self._capacity = _check_positive(capacity, "capacity")
        self._capacity_learned = False  # read from a storage: a new storage may change it
        self._min_window = _check_positive(min_window, "min_window")
        self._check_fits(self._min_window)
        self._screened_key = screened_key
        self._meta = _new_meta()
        self._window = torch.empty(0, dtype=torch.long)  # distinct slots, first-write order
        self._member = torch.zeros(0, dtype=torch.bool)  # slot -> in the window
        self._shared = False
        self._owner_pid = os.getpid()
        self._seen_storage = 0  # id() of the last storage checked by _see
        self._storage_ref: weakref.ref | None = None  # that storage, to share alongside it
        self._ndim = 1
        self._device = torch.device("cpu")
        self._views()
        _LIVE.add(self)

    def _views(self) -> None:
        self._m = np.frombuffer(self._meta, dtype=np.int64)  # a view, read and written in place

    # ------------------------------------------------------------------ public state
    @property
    def screening(self) -> bool:
        """Whether minibatches currently come from the post-change window only."""
        return bool(self._m[_SCREENING])

    @property
    def window_size(self) -> int:
        """Distinct slots in the post-change window (0 when not screening)."""
        return int(self._m[_SIZE])

    @property
    def min_window(self) -> int | None:
        """The smallest window that may be sampled from (``None``: each call's batch size, at
        most the buffer's where ``ScreenedReplayBuffer`` gave it one)."""
        return self._min_window

    @property
    def num_changes(self) -> int:
        """How many times :meth:`mark_change` has been called."""
        return int(self._m[_CHANGES])

    @property
    def capacity(self) -> int | None:
        """The storage's capacity (``None`` until given or read from the storage)."""
        return self._capacity

    @property
    def screened_key(self) -> NestedKey | None:
        """Where ``sample()`` reports whether items came from the window (``None``: nowhere)."""
        return self._screened_key

    @property
    def is_shared(self) -> bool:
        """Whether the window lives in shared memory (see :meth:`share_memory_`)."""
        return self._shared

    def mark_change(self, *, storage: Storage | None = None) -> None:
        """Start (or restart) screening: from now on sample only what is written after this.

        Args:
            storage: the buffer's storage, checked now (``ndim``, ``max_size``); default: the
                last storage this sampler has seen, if any.

        Raises:
            ValueError: the storage has more than one dimension, or its ``max_size`` differs
                from the ``capacity`` given to the sampler. Nothing changes then.
            RuntimeError: called in another process than the window's, which is not shared.
        """
        if not self._shared and os.getpid() != self._owner_pid:
            raise RuntimeError(
                "ChangePointSampler.mark_change() from another process, but the window lives in "
                "the owner's private memory: share it before the processes start ("
                "ScreenedReplayBuffer(shared=True) or rb.share(), or sampler.share_memory_())"
            )
        if storage is not None:
            self._see(storage)
        if self._ndim != 1:
            raise ValueError(
                f"ChangePointSampler cannot screen a storage with ndim={self._ndim}: the window "
                "tracks one transition per slot. Build the storage with ndim=1 and extend it "
                "with flattened data (e.g. batch.reshape(-1))."
            )
        if not self._shared and self._capacity is not None:
            size = min(self._capacity, _EAGER_ALLOC_LIMIT)
            if self._window.numel() < size:
                self._window = torch.empty(size, dtype=torch.long)
            if self._member.numel() < size:
                self._member = torch.zeros(size, dtype=torch.bool)
        self._member.zero_()
        m = self._m
        m[_SCREENING], m[_SIZE], m[_RUN] = 1, 0, -1
        m[_CHANGES] += 1

    # ------------------------------------------------------------------- write path
    def add(self, index: int | torch.Tensor | None) -> None:
        if index is None or not self._m[_SCREENING]:
            return  # None: the writer rejected the item; not screening: nothing to track
        self.extend(torch.as_tensor(index).reshape(1))

    def extend(self, index: torch.Tensor | tuple | None) -> None:
        if index is None or not self._m[_SCREENING]:
            return  # the screening flag is shared with other processes, even unshared
        self._extend_window(index)

    # Host-side bookkeeping whose sizes change with every write: kept out of torch.compile's
    # graphs, which would otherwise guard on the window's size and recompile at each call.
    @torch.compiler.disable
    def _extend_window(self, index: torch.Tensor | tuple) -> None:
        self._check_process()
        if isinstance(index, tuple) or (isinstance(index, torch.Tensor) and index.ndim > 1):
            # a change marked before the storage was seen: a window that can never grow would
            # refuse every draw; screening ends, and the next mark_change() refuses the storage
            self._end_screening()
            raise ValueError(
                "ChangePointSampler supports storages with ndim=1 (one transition per slot); "
                "flatten the data (e.g. batch.reshape(-1)) before extending the buffer"
            )
        index = torch.as_tensor(index).reshape(-1).to("cpu", torch.long)
        if index.numel() == 0:
            return
        low, top = (int(x) for x in torch.aminmax(index))
        if low < 0:  # items the writer rejected
            index = index[index >= 0]
            if index.numel() == 0:
                return
        self._add_slots(index, top)

    def _add_slots(self, index: torch.Tensor, top: int) -> None:
        m, cap = self._m, self._capacity
        n, run, k = int(m[_SIZE]), int(m[_RUN]), index.numel()
        if top >= self._member.numel():
            self._grow(top + 1)
        if n == 0 or run >= 0:  # still one run of consecutive slots?
            start = int(index[0]) if n == 0 else run
            expected = torch.arange(start + n, start + n + k)
            if cap is not None:
                expected = expected.remainder_(cap)
            if torch.equal(index, expected):
                if cap is not None and n + k >= cap:
                    self._end_screening()  # the run has covered every slot
                    return
                self._append(index, n, run=start)
                return
        fresh = index[~self._member[index]]
        if fresh.numel() == 0:
            return  # only slots already in the window were rewritten
        if fresh.numel() > 1:  # a slot written twice in one call counts once, at its first
            fresh = _first_occurrences(fresh)  # write: the window's order is what draws map
        if cap is not None and n + fresh.numel() >= cap:
            self._end_screening()
            return
        self._append(fresh, n, run=-1)

    def _append(self, slots: torch.Tensor, n: int, *, run: int) -> None:
        end = n + slots.numel()
        if end > self._window.numel():
            self._grow_window(end)
        self._window[n:end] = slots
        self._member[slots] = True
        self._m[_SIZE], self._m[_RUN] = end, run

    def _grow(self, slots: int) -> None:
        if self._capacity is not None and slots > self._capacity:
            raise ValueError(
                f"ChangePointSampler(capacity={self._capacity}) got a write at slot {slots - 1}: "
                "the capacity does not match the storage. Leave capacity=None to read it from "
                "the storage."
            )
        if self._shared:  # cannot happen: a shared window is allocated at full capacity
            raise RuntimeError("a shared ChangePointSampler window cannot grow")
        size = max(slots, 2 * self._member.numel(), 1024)
        if self._capacity is not None:
            size = min(size, self._capacity)
        member = torch.zeros(size, dtype=torch.bool)
        member[: self._member.numel()] = self._member
        self._member = member

    def _grow_window(self, size: int) -> None:
        size = max(size, 2 * self._window.numel(), 1024)
        if self._capacity is not None:
            size = min(size, self._capacity)
        window = torch.empty(size, dtype=torch.long)
        n = self.window_size
        window[:n] = self._window[:n]
        self._window = window

    def _end_screening(self) -> None:
        m = self._m
        m[_SCREENING], m[_SIZE], m[_RUN] = 0, 0, -1
        if not self._shared:  # free the memory; a shared window keeps its allocation
            self._window = torch.empty(0, dtype=torch.long)
            self._member = torch.zeros(0, dtype=torch.bool)

    # -------------------------------------------------------------- storage checks
    def _see(self, storage: Storage) -> None:
        """Check a storage the first time it is seen: dimensions, capacity, device."""
        if id(storage) != self._seen_storage:
            self._see_new(storage)

    @torch.compiler.disable  # keeps torch.compile from guarding on this one-off bookkeeping
    def _see_new(self, storage: Storage) -> None:
        self._ndim = int(storage.ndim)
        device = getattr(storage, "device", None)
        self._device = torch.device("cpu" if device in (None, "auto") else device)
        if self._ndim == 1:
            max_size = int(storage.max_size)
            learned = getattr(self, "_capacity_learned", False) and not self._shared
            if self._capacity is None or (learned and self._capacity != max_size):
                self._learn_capacity(max_size)  # a new storage (set_storage): its capacity
            elif self._capacity != max_size:
                raise ValueError(
                    f"ChangePointSampler(capacity={self._capacity}) does not match the storage "
                    f"{_storage_name(storage)}: pass capacity={max_size}, or leave it None to "
                    "read it from the storage"
                )
            shared = getattr(storage, "shared_init", False)
            if shared and not self._shared and os.getpid() == self._owner_pid:
                self.share_memory_()  # the storage is shared: so must the window be
        self._check_fits(self._min_window)
        self._seen_storage = id(storage)
        self._storage_ref = weakref.ref(storage)

    def _learn_capacity(self, capacity: int) -> None:
        self._capacity, self._capacity_learned = capacity, True
        n = self.window_size
        top = int(self._window[:n].max()) if n else -1
        if top >= capacity:
            raise ValueError(
                f"ChangePointSampler: the window holds slot {top}, beyond the storage's "
                f"max_size={capacity}"
            )
        self._member = self._member[:capacity].clone()
        self._window = self._window[:capacity].clone()
        if self.screening and n >= capacity:
            self._end_screening()
        elif self.screening:
            self._m[_RUN] = self._run_start(self._window[:n])

    def _run_start(self, window: torch.Tensor) -> int:
        """The window's first slot if it is one run of consecutive slots, else -1."""
        if window.numel() == 0:
            return -1
        start = int(window[0])
        expected = torch.arange(start, start + window.numel())
        if self._capacity is not None:
            expected = expected.remainder_(self._capacity)
        return start if torch.equal(window, expected) else -1

    # -------------------------------------------------------------------- read path
    def _required(self, batch_size: int) -> int:
        if self._min_window is not None:
            return self._min_window
        if self._default_min_window is not None:  # one buffer batch is enough for any draw
            batch_size = min(batch_size, self._default_min_window)
        cap = self._capacity
        if cap is not None and batch_size >= cap and not self._warned_fit:
            self._warned_fit = True  # a draw's size, not an option: warned, not refused
            warnings.warn(
                _never_fits("the batch size (min_window's default)", batch_size, cap), stacklevel=3
            )
        return batch_size

    def _check_fits(self, min_window: int | None) -> None:
        """Refuse a ``min_window`` the storage can never meet (see :func:`_never_fits`)."""
        if min_window is not None and self._capacity is not None and min_window >= self._capacity:
            raise ValueError(_never_fits("min_window", min_window, self._capacity))

    def can_sample(self, storage: Storage, batch_size: int) -> bool:
        self._see(storage)
        if self._m[_SCREENING]:
            return int(self._m[_SIZE]) >= self._required(batch_size)
        return len(storage) > 0

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        self._see(storage)
        if not self._m[_SCREENING]:
            return len(storage)
        n = int(self._m[_SIZE])
        return n if n >= self._required(batch_size) else 0

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        self._see(storage)
        if not self._m[_SCREENING]:
            if len(storage) == 0:
                raise RuntimeError(_EMPTY_STORAGE_ERROR)
            return storage._rand_given_ndim(batch_size), self._info(False, batch_size)
        return self._sample_window(batch_size)

    @torch.compiler.disable  # as _extend_window: the window's size is not a graph constant
    def _sample_window(self, batch_size: int) -> tuple[torch.Tensor, dict]:
        _, n, _, start = self._m.tolist()
        self._check_process("draw")
        if n < self._required(batch_size):
            raise WindowTooSmallError(
                f"Experience Screening: only {n} transition(s) were written since the last "
                f"mark_change(), fewer than min_window={self._required(batch_size)}. Collect "
                "more before sampling: the buffer's can_sample() is False until then, so a "
                "training loop can skip its update steps (or lower min_window)."
            )
        if batch_size == 0:  # as RandomSampler: an empty draw, even from an empty window
            index = torch.empty(0, dtype=torch.long)
        elif start >= 0:  # one run of slots: draw inside it directly
            index = torch.randint(start, start + n, (batch_size,), generator=self._rng)
            if self._capacity is not None and start + n > self._capacity:
                index.remainder_(self._capacity)
        else:
            pick = torch.randint(0, n, (batch_size,), generator=self._rng)
            index = self._window.index_select(0, pick)
        if self._device.type != "cpu":
            index = index.to(self._device)
        return index, self._info(True, batch_size)

    def _info(self, screened: bool, batch_size: int) -> dict[str, Any]:
        if self._screened_key is None:
            return {}
        return {self._screened_key: torch.full((batch_size,), screened, device=self._device)}

    # ---------------------------------------------------------------------- state
    def _empty(self) -> None:
        self._end_screening()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(screening={self.screening}, window_size={self.window_size}, "
            f"capacity={self._capacity}, min_window={self._min_window})"
        )
