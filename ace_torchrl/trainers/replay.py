"""TorchRL's ``ReplayBufferTrainer`` for a buffer that cannot always serve a batch.

After a change, an Experience Screening buffer (:class:`~ace_torchrl.data.ScreenedReplayBuffer`,
or any buffer with a :class:`~ace_torchrl.data.ChangePointSampler`) samples only from what was
written since, and refuses to while that holds fewer than ``min_window`` transitions
(``WindowTooSmallError``). TorchRL's own hook samples at every optimisation step, so
``Trainer.train()`` stopped at the first batch after a change smaller than a minibatch.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.trainers import ReplayBufferTrainer, Trainer

from ace_torchrl.compat import TORCHRL_VERSION, _sampler_can_sample

__all__ = ["ScreenedReplayBufferTrainer"]

#: Whether the installed torchrl's ``Trainer`` takes a batch with no update (0.15's does;
#: 0.11's logs the batch's average losses, ``None`` then, and raises a ``TypeError``).
TRAINER_TAKES_SKIPPED_BATCHES: bool = hasattr(Trainer, "_post_optim_complete_log_hook")


class ScreenedReplayBufferTrainer(ReplayBufferTrainer):
    """TorchRL's ``ReplayBufferTrainer`` that skips a batch's updates while its buffer cannot
    serve a minibatch.

    ``sample`` raises ``StopIteration`` while the buffer's ``can_sample(batch_size)`` is
    False (with ``iterate=True``, at the buffer's own batch size, which its iterator draws): TorchRL's ``Trainer.optim_steps`` takes that as the end of the batch's updates,
    and the next batch tries again. Training goes on through a change, with no update until
    the screening window holds a minibatch, as the package's runner does. ``skipped`` counts
    the batches whose updates were skipped. Arguments and :meth:`register` are TorchRL's;
    a ``Trainer`` that cannot take a batch with no update (torchrl 0.11's) is refused there.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> from ace_torchrl.data import ScreenedReplayBuffer
        >>> rb = ScreenedReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
        >>> hook = ScreenedReplayBufferTrainer(rb, batch_size=4)
        >>> _ = rb.extend(TensorDict({"x": torch.zeros(8)}, [8]))
        >>> hook.sample(None)["x"].shape
        torch.Size([4])
        >>> rb.mark_change()  # the window is empty: no minibatch to serve yet
        >>> hook.sample(None)
        Traceback (most recent call last):
        ...
        StopIteration
        >>> hook.skipped
        1
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.skipped = 0

    def register(self, trainer: Trainer, name: str = "replay_buffer") -> None:
        if not TRAINER_TAKES_SKIPPED_BATCHES:
            version = ".".join(map(str, TORCHRL_VERSION))
            raise RuntimeError(
                f"ScreenedReplayBufferTrainer: this torchrl's Trainer ({version}) fails on a "
                "batch with no update (it logs the batch's average losses, None then), so "
                "the batches it would skip could not be skipped: use torchrl 0.15, or a loop "
                "that asks buffer.can_sample() before it samples"
            )
        super().register(trainer, name)

    def _can_sample(self) -> bool:
        rb = self.replay_buffer
        # iterate=True draws through the buffer's iterator, at the buffer's own batch size
        size = rb._batch_size if self.iterate else self.batch_size or rb._batch_size
        if hasattr(rb, "can_sample"):
            return bool(rb.can_sample(size))
        return _sampler_can_sample(rb.sampler, rb.storage, size)

    def sample(self, batch: TensorDictBase) -> TensorDictBase:
        if not self._can_sample():  # with iterate=True too: its iterator's sample() raises
            self.skipped += 1
            raise StopIteration  # Trainer.optim_steps: this batch's updates end here
        return super().sample(batch)
