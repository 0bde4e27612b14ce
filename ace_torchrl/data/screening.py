"""Experience Screening (ES, the paper's section 3.1) as a TorchRL sampler and replay buffer.

After an environment change, minibatches come only from experience collected since the change
(the paper's temporary buffer D'), until the main buffer D has been overwritten by it; then
sampling is uniform over D again. :class:`ChangePointSampler` does this inside any TorchRL
replay buffer; :class:`ScreenedReplayBuffer` is a ``TensorDictReplayBuffer`` that uses it.

Design note: the sampler learns which slots are "new" from :meth:`Sampler.extend`, which the
buffer calls with exactly the storage indices it just wrote. It keeps those indices, in
write order, in a flat index array (the *window*), so it is correct for any writer order (a
storage that is not full yet, a writer that picks its own slots). With TorchRL's circular
writer the window is one contiguous run of slots, possibly wrapping around the end: the
sampler notices and draws a minibatch with a single ``randint`` over that run (plus one
``remainder`` once it wraps), otherwise with one ``randint`` and one gather. Either way there
is no scan over the storage. Screening ends once ``capacity`` transitions have been written
since the change: the circular writer has then overwritten every slot.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["ChangePointSampler", "ScreenedReplayBuffer", "WindowTooSmallError"]

_EMPTY_STORAGE_ERROR = "Cannot sample from an empty storage."


class WindowTooSmallError(RuntimeError):
    """Raised by a screened ``sample()`` while the post-change window is below ``min_window``."""


def _check_positive(value: int | None, name: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an int >= 1 or None, got {value!r}")
    return value


class ChangePointSampler(Sampler):
    """Uniform sampling that, after :meth:`mark_change`, draws only post-change transitions.

    * Before any change, and after screening ends: uniform with replacement over the storage
      (exactly :class:`~torchrl.data.RandomSampler`).
    * After :meth:`mark_change` (*screening*): uniform with replacement over the slots
      written since the call (the paper's D'). A new :meth:`mark_change` restarts the
      window, also during screening.
    * Screening ends by itself once ``capacity`` transitions have been written since the
      change, i.e. the storage has been fully overwritten.
    * While the window holds fewer than ``min_window`` transitions, :meth:`can_sample` is
      ``False`` and :meth:`sample` raises :class:`WindowTooSmallError`, so a training loop
      can skip its updates until enough new experience has arrived.

    The info returned with every sample holds ``"screened"`` (bool): whether the batch came
    from the window. A :class:`~torchrl.data.TensorDictReplayBuffer` writes it into the batch.

    Args:
        capacity: the storage's capacity; default: read from the storage at the first
            ``sample``/``can_sample`` (until then screening cannot end by itself).

    Keyword Args:
        min_window: smallest window that may be sampled from; default the requested batch
            size (DESIGN.md 2.4).

    Raises:
        ValueError: ``capacity`` or ``min_window`` is not an int >= 1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(
        ...     storage=LazyTensorStorage(100), sampler=ChangePointSampler(), batch_size=8
        ... )
        >>> _ = rb.extend(TensorDict({"phase": torch.zeros(60)}, [60]))
        >>> rb.sampler.mark_change()
        >>> rb.can_sample()  # the window is still empty
        False
        >>> _ = rb.extend(TensorDict({"phase": torch.ones(10)}, [10]))
        >>> batch = rb.sample()
        >>> bool((batch["phase"] == 1).all()), bool(batch["screened"].all())
        (True, True)
        >>> rb.sampler.window_size
        10
    """

    requires_shared_state = True

    def __init__(self, capacity: int | None = None, *, min_window: int | None = None) -> None:
        self._capacity = _check_positive(capacity, "capacity")
        self._min_window = _check_positive(min_window, "min_window")
        self._screening = False
        self._since_change = 0
        self._window = torch.empty(0, dtype=torch.long)
        self._run_start: int | None = None  # first slot of a contiguous window, else None
        self._num_changes = 0
        self._device: torch.device | None = None
        self._true = torch.tensor(True)
        self._false = torch.tensor(False)

    # ------------------------------------------------------------------ public state
    @property
    def screening(self) -> bool:
        """Whether minibatches currently come from the post-change window only."""
        return self._screening

    @property
    def window_size(self) -> int:
        """Transitions in the post-change window (0 when not screening)."""
        return self._since_change if self._screening else 0

    @property
    def min_window(self) -> int | None:
        """The smallest window that may be sampled from (``None``: the batch size)."""
        return self._min_window

    @property
    def num_changes(self) -> int:
        """How many times :meth:`mark_change` has been called."""
        return self._num_changes

    def mark_change(self) -> None:
        """Start (or restart) screening: from now on sample only what is written after this."""
        self._screening = True
        self._since_change = 0
        self._num_changes += 1
        if self._capacity is not None and self._window.numel() < self._capacity:
            self._window = torch.empty(self._capacity, dtype=torch.long)

    # ------------------------------------------------------------------- write path
    def add(self, index: int | torch.Tensor) -> None:
        self.extend(torch.as_tensor(index).reshape(1))

    def extend(self, index: torch.Tensor | tuple) -> None:
        if not self._screening:
            return
        if isinstance(index, tuple) or (isinstance(index, torch.Tensor) and index.ndim > 1):
            raise ValueError(
                "ChangePointSampler supports storages with ndim=1 (one transition per slot); "
                "flatten the data (e.g. batch.reshape(-1)) before extending the buffer"
            )
        index = torch.as_tensor(index).reshape(-1).to("cpu", torch.long)
        k = index.numel()
        if self._capacity is not None and self._since_change + k >= self._capacity:
            self._end_screening()  # every slot has now been written since the change
            return
        end = self._since_change + k
        if end > self._window.numel():  # capacity unknown yet: grow geometrically
            grown = torch.empty(max(end, 2 * self._window.numel(), 1024), dtype=torch.long)
            grown[: self._since_change] = self._window[: self._since_change]
            self._window = grown
        self._window[self._since_change : end] = index
        self._track_run(index)
        self._since_change = end

    def _track_run(self, index: torch.Tensor) -> None:
        """Keep ``_run_start`` while the window stays one run of consecutive slots."""
        if self._since_change == 0:
            self._run_start = int(index[0])
        elif self._run_start is None:
            return
        expected = self._run_start + self._since_change + torch.arange(index.numel())
        if self._capacity is not None:
            expected = expected.remainder_(self._capacity)
        if not torch.equal(index, expected):
            self._run_start = None

    def _end_screening(self) -> None:
        self._screening = False
        self._since_change = 0
        self._run_start = None
        self._window = torch.empty(0, dtype=torch.long)

    def _learn_capacity(self, storage: Storage) -> None:
        if self._capacity is None:
            self._capacity = int(storage.max_size)
            if self._screening and self._since_change >= self._capacity:
                self._end_screening()
            elif self._screening and self._run_start is not None:
                self._recheck_run()
        if self._device is None:
            device = getattr(storage, "device", None)
            self._device = torch.device("cpu") if device is None else torch.device(device)

    def _recheck_run(self) -> None:
        window = self._window[: self._since_change]
        if window.numel() == 0:
            self._run_start = None
            return
        self._run_start, n = int(window[0]), window.numel()
        expected = self._run_start + torch.arange(n)
        if self._capacity is not None:
            expected = expected.remainder_(self._capacity)
        if not torch.equal(window, expected):
            self._run_start = None

    # -------------------------------------------------------------------- read path
    def _required(self, batch_size: int) -> int:
        return self._min_window if self._min_window is not None else batch_size

    def can_sample(self, storage: Storage, batch_size: int) -> bool:
        self._learn_capacity(storage)
        if self._screening:
            return self._since_change >= self._required(batch_size)
        return len(storage) > 0

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        self._learn_capacity(storage)
        return self._since_change if self._screening else len(storage)

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        self._learn_capacity(storage)
        if not self._screening:
            if len(storage) == 0:
                raise RuntimeError(_EMPTY_STORAGE_ERROR)
            return storage._rand_given_ndim(batch_size), {"screened": self._false}
        n = self._since_change
        if n < self._required(batch_size):
            raise WindowTooSmallError(
                f"Experience Screening: only {n} transition(s) were written since the last "
                f"mark_change(), fewer than min_window={self._required(batch_size)}. Collect "
                "more before sampling: the buffer's can_sample() is False until then, so a "
                "training loop can skip its update steps (or lower min_window)."
            )
        start = self._run_start
        if start is not None:  # one run of slots: draw inside it directly
            index = torch.randint(start, start + n, (batch_size,), generator=self._rng)
            if start + n > self._capacity:
                index.remainder_(self._capacity)
        else:
            pick = torch.randint(0, n, (batch_size,), generator=self._rng)
            index = self._window.index_select(0, pick)
        if self._device.type != "cpu":
            index = index.to(self._device)
        return index, {"screened": self._true}

    # ---------------------------------------------------------------------- state
    def _empty(self) -> None:
        self._end_screening()

    def state_dict(self) -> dict[str, Any]:
        return OrderedDict(
            screening=self._screening,
            since_change=self._since_change,
            window=self._window[: self._since_change].clone(),
            num_changes=self._num_changes,
            capacity=-1 if self._capacity is None else self._capacity,
            min_window=-1 if self._min_window is None else self._min_window,
        )

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        capacity = int(state_dict["capacity"])
        min_window = int(state_dict["min_window"])
        self._capacity = None if capacity < 0 else capacity
        self._min_window = None if min_window < 0 else min_window
        self._screening = bool(state_dict["screening"])
        self._since_change = int(state_dict["since_change"])
        self._num_changes = int(state_dict["num_changes"])
        window = torch.as_tensor(state_dict["window"], dtype=torch.long).reshape(-1)
        size = max(window.numel(), self._capacity or 0) if self._screening else window.numel()
        self._window = torch.empty(size, dtype=torch.long)
        self._window[: window.numel()] = window
        self._recheck_run()

    def dumps(self, path: str | Path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = dict(self.state_dict())
        state = {k: torch.as_tensor(v) for k, v in state.items()}
        TensorDict(state, batch_size=[]).memmap(path)

    def loads(self, path: str | Path) -> None:
        self.load_state_dict(TensorDict.load_memmap(path).to_dict())

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(screening={self._screening}, window_size={self.window_size}, "
            f"capacity={self._capacity}, min_window={self._min_window})"
        )


class ScreenedReplayBuffer(TensorDictReplayBuffer):
    """A :class:`~torchrl.data.TensorDictReplayBuffer` that samples with a :class:`ChangePointSampler`.

    Everything else is TorchRL's: ``extend``, ``sample``, ``can_sample``, ``state_dict``,
    ``dumps``/``loads``, transforms, prefetching. The buffer adds :meth:`mark_change` and the
    sampler's read-only ``screening`` and ``window_size``.

    Keyword Args:
        storage: default ``LazyTensorStorage(1_000_000)`` (MADDPG's buffer size).
        sampler: a :class:`ChangePointSampler`; default one with this buffer's capacity.
        min_window: forwarded to the default sampler (default: the batch size).
        **kwargs: the rest of :class:`~torchrl.data.TensorDictReplayBuffer`'s arguments
            (``batch_size``, ``writer``, ``transform``, ``generator``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> rb = ScreenedReplayBuffer(storage=LazyTensorStorage(1000), batch_size=4)
        >>> _ = rb.extend(TensorDict({"x": torch.zeros(100)}, [100]))
        >>> rb.mark_change()
        >>> _ = rb.extend(TensorDict({"x": torch.ones(4)}, [4]))
        >>> rb.screening, rb.window_size, float(rb.sample()["x"].min())
        (True, 4, 1.0)
    """

    def __init__(
        self,
        *,
        storage: Storage | None = None,
        sampler: ChangePointSampler | None = None,
        min_window: int | None = None,
        **kwargs: Any,
    ) -> None:
        if storage is None:
            storage = LazyTensorStorage(1_000_000)
        if sampler is None:
            sampler = ChangePointSampler(int(storage.max_size), min_window=min_window)
        elif not isinstance(sampler, ChangePointSampler):
            raise TypeError(
                f"sampler must be a ChangePointSampler, got {type(sampler).__name__}; use a "
                "plain TensorDictReplayBuffer for other samplers"
            )
        elif min_window is not None:
            raise ValueError("min_window is a sampler option: pass it to ChangePointSampler")
        super().__init__(storage=storage, sampler=sampler, **kwargs)

    def mark_change(self) -> None:
        """Start screening: sample only what is written from now on (see the sampler)."""
        with self._replay_lock, self._write_lock:
            self._sampler.mark_change()

    @property
    def screening(self) -> bool:
        """Whether minibatches currently come from the post-change window only."""
        return self._sampler.screening

    @property
    def window_size(self) -> int:
        """Transitions written since the last change (0 when not screening)."""
        return self._sampler.window_size
