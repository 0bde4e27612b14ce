"""``ScreenedReplayBuffer``: a ``TensorDictReplayBuffer`` that samples with a ChangePointSampler.

The sampler alone screens inside any TorchRL buffer. The buffer adds what a sampler cannot see
from where it sits: a change drops the batches already prefetched, ``rb[i] = ...`` writes enter
the window, ``share()`` moves the window into shared memory with the rest of the buffer, and the
storage is checked when the buffer is built (or first used, with a storage factory or delayed
initialisation), before anything is written.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torchrl.data import LazyTensorStorage, ListStorage
from torchrl.data.replay_buffers.storages import Storage

from ace_torchrl.compat import TensorDictReplayBuffer
from ace_torchrl.data.screening import ChangePointSampler

__all__ = ["ScreenedReplayBuffer"]


class ScreenedReplayBuffer(TensorDictReplayBuffer):
    """A :class:`~torchrl.data.TensorDictReplayBuffer` that samples with a :class:`ChangePointSampler`.

    Everything else is TorchRL's: ``extend``, ``add``, ``sample``, ``can_sample``,
    ``state_dict``/``load_state_dict``, ``dumps``/``loads``, writers, transforms, prefetching,
    storage factories, ensembles. The buffer adds :meth:`mark_change` and the sampler's
    read-only ``screening`` and ``window_size``, and keeps the window in step with the buffer:

    * :meth:`mark_change` drops prefetched batches (drawn before the change) and checks the
      storage (a storage with ``ndim > 1`` is refused there, before anything is written);
    * ``rb[i] = data`` puts the written slots into the window;
    * ``share()`` (or ``shared=True``, or a storage built with ``shared_init=True``) puts the
      window into shared memory, so writes from other processes are screened in;
    * a sampler ``capacity`` that differs from the storage's ``max_size`` is refused.

    Keyword Args:
        storage: a storage or a storage factory; default ``LazyTensorStorage(1_000_000)``
            (MADDPG's buffer size).
        sampler: a :class:`ChangePointSampler` (or a factory of one); default one that reads
            its capacity from the storage.
        min_window: forwarded to the default sampler; default each ``sample()``'s batch
            size, but at most the buffer's ``batch_size`` when one is given: one batch of new
            transitions is enough for any draw (so a ``ReplayBufferEnsemble``, which draws
            several sub-batches from one member in one call, samples a member it counted as
            able to serve one).
        screened_key: forwarded to the default sampler (default ``None``: batches carry the
            same keys as with ``RandomSampler``).
        **kwargs: the rest of :class:`~torchrl.data.TensorDictReplayBuffer`'s arguments
            (``batch_size``, ``writer``, ``transform``, ``generator``, ``prefetch``, ...).

    Raises:
        TypeError: ``sampler`` is not a :class:`ChangePointSampler`.
        ValueError: ``min_window``/``screened_key`` given with an explicit sampler, or the
            sampler's capacity does not match the storage.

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
        >>> rb[0] = TensorDict({"x": torch.tensor(2.0)}, [])  # an explicit write is new data
        >>> rb.window_size
        5
    """

    def __init__(
        self,
        *,
        storage: Storage | Any | None = None,
        sampler: ChangePointSampler | Any | None = None,
        min_window: int | None = None,
        screened_key: Any | None = None,
        **kwargs: Any,
    ) -> None:
        if storage is None:
            storage = LazyTensorStorage(1_000_000)
        if sampler is None:
            sampler = ChangePointSampler(min_window=min_window, screened_key=screened_key)
            batch_size = kwargs.get("batch_size")
            if min_window is None and type(batch_size) is int and batch_size > 0:
                sampler._default_min_window = batch_size  # a draw's cap; not in the state
        elif min_window is not None or screened_key is not None:
            raise ValueError(
                "min_window and screened_key are sampler options: pass them to ChangePointSampler"
            )
        elif not isinstance(sampler, ChangePointSampler) and not _is_factory(sampler):
            raise TypeError(_wrong_sampler(sampler))
        super().__init__(storage=storage, sampler=sampler, **kwargs)

    def _init(self) -> None:
        if self._initialized:
            return
        failed = self.__dict__.get("_init_error")
        if failed is not None:  # TorchRL's _init consumed the components: the same error again
            raise failed
        super()._init()
        try:
            if not isinstance(self._sampler, ChangePointSampler):
                raise TypeError(_wrong_sampler(self._sampler))
            self._sampler._see(self._storage)  # capacity, ndim, shared_init
            if self.shared:
                self._sampler.share_memory_()
        except Exception as error:
            self._initialized = False
            self._init_error = error
            raise

    def _ensure_init(self) -> None:
        if not self._initialized:
            self._init()

    def share(self, shared: bool = True) -> ScreenedReplayBuffer:
        """TorchRL's ``share()``, and the window moves into shared memory with the buffer."""
        super().share(shared)
        if shared and getattr(self, "_initialized", False):
            self._sampler.share_memory_()
        return self

    def mark_change(self) -> None:
        """Start screening: sample only what is written from now on (see the sampler).

        Batches prefetched before the call are dropped, so the next ``sample()`` is post-change.

        Raises:
            ValueError: the storage has more than one dimension (nothing changes then).
        """
        self._ensure_init()
        with self._futures_lock:  # no new prefetch can be queued while we hold it
            if self._prefetch:
                self._clear_prefetch_queue_locked()
            with self._replay_lock, self._write_lock:
                self._sampler.mark_change(storage=self._storage)

    def __setitem__(self, index: Any, value: Any) -> None:
        super().__setitem__(index, value)
        if isinstance(index, tuple) and len(index) == 1 and not isinstance(index[0], str):
            index = index[0]  # (slots,): the slots
        if isinstance(index, (str, tuple)):
            return  # a key or key path (TorchRL reads ("x",) as one): one field of every item
        with self._replay_lock, self._write_lock:
            if self._sampler.screening:
                self._sampler.extend(self._written_slots(index))

    def _written_slots(self, index: Any) -> torch.Tensor:
        """The flat slots ``storage[index] = ...`` wrote that sampling can reach."""
        storage = self._storage
        # negative indices count from the end of the list (ListStorage) or of the allocation
        span = len(storage) if isinstance(storage, ListStorage) else int(storage.max_size)
        if isinstance(index, slice):
            slots = torch.arange(*index.indices(span))
        else:
            slots = torch.as_tensor(np.asarray(index) if isinstance(index, list) else index)
            if slots.dtype == torch.bool:
                slots = slots.reshape(-1).nonzero().squeeze(-1)
            slots = slots.reshape(-1).to("cpu", torch.long)
            slots = torch.where(slots < 0, slots + span, slots)
        return slots[slots < len(storage)]  # slots past the length are not sampleable

    @property
    def screening(self) -> bool:
        """Whether minibatches currently come from the post-change window only."""
        self._ensure_init()
        return self._sampler.screening

    @property
    def window_size(self) -> int:
        """Distinct slots written since the last change (0 when not screening)."""
        self._ensure_init()
        return self._sampler.window_size


def _is_factory(obj: Any) -> bool:
    if isinstance(obj, type):
        return issubclass(obj, ChangePointSampler)
    return callable(obj) and not hasattr(obj, "sample")


def _wrong_sampler(sampler: Any) -> str:
    name = sampler.__name__ if isinstance(sampler, type) else type(sampler).__name__
    return (
        f"sampler must be a ChangePointSampler (or a factory of one), got {name}; use a "
        "plain TensorDictReplayBuffer for other samplers"
    )
