"""One place for the TorchRL API differences across the supported range (torchrl 0.11-0.15).

The package supports every torchrl release from 0.11 (the newest that BenchMARL 1.5.2
accepts) to 0.15, each with its matching tensordict. Where their APIs differ, the rest of
the package imports the name from here instead of from torchrl, so the version checks live
in one module:

- :class:`Collector`: torchrl 0.13 added the ``auto_register_policy_transforms`` keyword
  (whether the collector appends the transforms a policy asks for, e.g. the
  ``InitTracker`` that Ornstein-Uhlenbeck noise needs, to the env). Older collectors never
  register them, so on torchrl < 0.13 the keyword is accepted when it asks for that
  behaviour (``False`` or ``None``) and refused when it asks for the opposite.
- :class:`TensorDictReplayBuffer` and :class:`TensorDictPrioritizedReplayBuffer`: torchrl
  0.14 added ``ReplayBuffer.can_sample(batch_size=None)`` (asks the sampler whether it can
  serve a batch, which is how Experience Screening's ``min_window`` is honoured). On older
  releases these subclasses add that method with the same meaning (and the private
  ``_clear_prefetch_queue_locked`` that ``ScreenedReplayBuffer.mark_change`` calls).
- :func:`WandbLogger`: torchrl 0.15's logger takes ``log_env_packages`` (and logs the
  installed packages by default); older ones pass unknown keywords on to ``wandb.init``,
  which refuses it. They never log packages, so ``False``/``None`` is accepted there.
- :func:`expand_like`: torchrl 0.14's ``LossModule._expand_loss_mask`` (how a ``[B]``
  weight, mask or reward reaches a ``[B, N]`` per-agent loss), for the releases before it.
- :data:`HAS_TORCHRL_EXTENSION`: whether torchrl's C++ extension loaded. It is built
  against one torch release; torchrl 0.14 and 0.15 load it with torch 2.14, torchrl
  0.11-0.13 need an older torch than the supported 2.13-2.14. Only prioritized replay
  (``PrioritizedSampler``, the ``per`` baseline) needs it; the rest of this package does not.

Examples:
    >>> from ace_torchrl.compat import TORCHRL_VERSION, Collector
    >>> from ace_torchrl.envs import make_tag_env
    >>> env = make_tag_env("vmas", num_envs=2, seed=0)
    >>> collector = Collector(
    ...     env, None, frames_per_batch=50, total_frames=50, auto_register_policy_transforms=False
    ... )
    >>> batch = next(iter(collector))
    >>> tuple(batch.batch_size)
    (2, 25)
    >>> collector.shutdown()
    >>> TORCHRL_VERSION >= (0, 11)
    True
"""

from __future__ import annotations

import concurrent.futures
import importlib
import importlib.metadata
import inspect
from typing import Any

import torchrl.collectors as _collectors
import torchrl.data as _rb

__all__ = [
    "HAS_AUTO_REGISTER_POLICY_TRANSFORMS",
    "HAS_BUFFER_CAN_SAMPLE",
    "HAS_TORCHRL_EXTENSION",
    "TORCHRL_VERSION",
    "Collector",
    "TensorDictPrioritizedReplayBuffer",
    "TensorDictReplayBuffer",
    "WandbLogger",
    "expand_like",
]


def _release(version: str) -> tuple[int, ...]:
    """The numeric release of a version string: ``"0.15.0+cu130"`` -> ``(0, 15, 0)``."""
    numbers = []
    for part in version.split("+")[0].split("."):
        digits = "".join(ch for ch in part if ch.isdigit())
        if not digits or digits != part:
            break
        numbers.append(int(digits))
    return tuple(numbers)


#: The installed torchrl release as a tuple of ints, e.g. ``(0, 15, 0)``; compare it with a
#: tuple (``TORCHRL_VERSION >= (0, 13)``).
TORCHRL_VERSION: tuple[int, ...] = _release(importlib.metadata.version("torchrl"))

#: Whether the installed torchrl's collectors take ``auto_register_policy_transforms``
#: (torchrl >= 0.13).
HAS_AUTO_REGISTER_POLICY_TRANSFORMS: bool = TORCHRL_VERSION >= (0, 13)


def _extension_loads() -> bool:
    try:
        importlib.import_module("torchrl._torchrl")
    except ImportError:
        return False
    return True


#: Whether torchrl's C++ extension (segment trees for ``PrioritizedSampler``) loads with the
#: installed torch.
HAS_TORCHRL_EXTENSION: bool = _extension_loads()

#: Whether the installed torchrl's replay buffers have ``can_sample`` (torchrl >= 0.14).
HAS_BUFFER_CAN_SAMPLE: bool = hasattr(_rb.ReplayBuffer, "can_sample")

if HAS_AUTO_REGISTER_POLICY_TRANSFORMS:
    Collector = _collectors.Collector
else:

    class Collector(_collectors.Collector):  # type: ignore[no-redef]
        """torchrl's single-process ``Collector``, taking the torchrl >= 0.13 keywords.

        On torchrl < 0.13 a collector never adds a policy's transforms to the env, so
        ``auto_register_policy_transforms`` may be ``None`` or ``False`` (the behaviour that
        release has) and is refused when ``True``. Every other argument goes to torchrl's
        ``Collector`` unchanged.

        Examples:
            >>> from ace_torchrl.compat import Collector
            >>> from ace_torchrl.envs import make_tag_env
            >>> env = make_tag_env("vmas", num_envs=2, seed=0)
            >>> c = Collector(env, None, frames_per_batch=50, total_frames=50)
            >>> c.shutdown()
        """

        def __init__(
            self, *args: Any, auto_register_policy_transforms: bool | None = None, **kwargs: Any
        ) -> None:
            if auto_register_policy_transforms:
                raise ValueError(
                    "auto_register_policy_transforms=True needs torchrl >= 0.13 (installed: "
                    f"{'.'.join(map(str, TORCHRL_VERSION))}); add the policy's transforms "
                    "(e.g. InitTracker) to the env yourself and pass False"
                )
            super().__init__(*args, **kwargs)


def _sampler_can_sample(sampler: Any, storage: Any, batch_size: int) -> bool:
    """torchrl 0.15's ``Sampler.can_sample(storage, batch_size)`` for an older sampler.

    A sampler with its own ``can_sample`` (``ChangePointSampler``) is asked. torchrl's
    ``SamplerWithoutReplacement`` (and its subclasses) with ``drop_last=True`` needs a whole
    batch stored, as its ``sample()`` refuses less; any other sampler needs the storage to hold
    anything. torchrl 0.15's ``SliceSampler`` and ``SamplerEnsemble`` rules, which count
    trajectory windows and ensemble members, are not mirrored: for those samplers the answer
    is refused (``NotImplementedError``) rather than a guess that ``sample()`` may contradict.
    """
    ask = getattr(sampler, "can_sample", None)
    if ask is not None:
        return bool(ask(storage, batch_size))
    if isinstance(sampler, (_rb.SliceSampler, _rb.SamplerEnsemble)):
        raise NotImplementedError(
            f"can_sample() with a {type(sampler).__name__} needs torchrl >= 0.14 (installed: "
            f"{'.'.join(map(str, TORCHRL_VERSION))}), whose sampler counts the trajectories or "
            "members that can serve the batch; call sample() and catch its error instead"
        )
    if isinstance(sampler, _rb.SamplerWithoutReplacement) and sampler.drop_last:
        return len(storage) >= batch_size
    return len(storage) > 0


class _CanSample:
    """torchrl 0.14's ``can_sample(batch_size=None)`` (and the prefetch-queue helper behind
    its ``ReplayBuffer`` subclasses), for older buffers."""

    _batch_size: int | None

    def can_sample(self, batch_size: int | None = None) -> bool:
        """Whether ``sample()`` can serve ``batch_size`` (default: the buffer's batch size).

        As torchrl 0.15's: a buffer built with ``delayed_init`` is initialised first, a missing
        batch size is a ``RuntimeError``, and the sampler decides (see
        :func:`_sampler_can_sample`).
        """
        if getattr(self, "_delayed_init", False) and not self.initialized:  # type: ignore[attr-defined]
            self._init()  # type: ignore[attr-defined]
        if batch_size is None:
            batch_size = self._batch_size
        if batch_size is None:
            raise RuntimeError(
                "batch_size not specified. Configure it on the replay buffer "
                "or pass it to can_sample()."
            )
        with self._replay_lock, self._write_lock:  # type: ignore[attr-defined]
            return _sampler_can_sample(self._sampler, self._storage, batch_size)  # type: ignore[attr-defined]

    def _clear_prefetch_queue_locked(self) -> None:
        """Cancel and drop the prefetched batches (torchrl 0.14's helper; hold the futures lock)."""
        futures = tuple(self._prefetch_queue)  # type: ignore[attr-defined]
        for future in futures:
            future.cancel()
        if futures:
            concurrent.futures.wait(futures)
        self._prefetch_queue.clear()  # type: ignore[attr-defined]


if HAS_BUFFER_CAN_SAMPLE:
    TensorDictReplayBuffer = _rb.TensorDictReplayBuffer
    TensorDictPrioritizedReplayBuffer = _rb.TensorDictPrioritizedReplayBuffer
else:

    class TensorDictReplayBuffer(_CanSample, _rb.TensorDictReplayBuffer):  # type: ignore[no-redef]
        """torchrl's ``TensorDictReplayBuffer`` with torchrl 0.14's ``can_sample()``.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from torchrl.data import LazyTensorStorage
            >>> from ace_torchrl.compat import TensorDictReplayBuffer
            >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=2)
            >>> rb.can_sample()
            False
            >>> _ = rb.extend(TensorDict({"x": torch.zeros(3)}, [3]))
            >>> rb.can_sample()
            True
        """

    class TensorDictPrioritizedReplayBuffer(  # type: ignore[no-redef]
        _CanSample, _rb.TensorDictPrioritizedReplayBuffer
    ):
        """torchrl's ``TensorDictPrioritizedReplayBuffer`` with torchrl 0.14's ``can_sample()``."""


def WandbLogger(*args: Any, log_env_packages: bool | None = None, **kwargs: Any) -> Any:
    """torchrl's ``WandbLogger``, taking torchrl 0.15's ``log_env_packages`` on every release.

    Args:
        *args: torchrl's ``WandbLogger`` arguments (``exp_name``, ``offline``, ...).
        log_env_packages: whether to log the installed packages to wandb (torchrl >= 0.15;
            its default there is ``True``). Older releases never log them, so ``None`` and
            ``False`` are accepted there and ``True`` is refused.
        **kwargs: the rest of torchrl's ``WandbLogger`` keywords.

    Returns:
        A ``torchrl.record.loggers.WandbLogger``.

    Raises:
        ValueError: ``log_env_packages=True`` on a torchrl that cannot do it.

    Examples:
        >>> import tempfile
        >>> from ace_torchrl.compat import WandbLogger
        >>> with tempfile.TemporaryDirectory() as d:  # doctest: +SKIP
        ...     logger = WandbLogger("run", offline=True, save_dir=d, log_env_packages=False)
    """
    from torchrl.record.loggers import WandbLogger as _WandbLogger

    if "log_env_packages" in inspect.signature(_WandbLogger.__init__).parameters:
        if log_env_packages is not None:
            kwargs["log_env_packages"] = log_env_packages
    elif log_env_packages:
        raise ValueError(
            "log_env_packages=True needs torchrl >= 0.15 (installed: "
            f"{'.'.join(map(str, TORCHRL_VERSION))}); pass False or leave it out"
        )
    return _WandbLogger(*args, **kwargs)


def expand_like(tensor: Any, shape: Any) -> Any:
    """``tensor`` (a per-sample weight, mask or reward) broadcast to a loss of ``shape`` as
    torchrl >= 0.14's ``LossModule._expand_loss_mask`` broadcasts it: trailing singleton
    dimensions beyond the loss's are dropped and missing ones added on the right, so a
    ``[B]`` or ``[B, 1]`` tensor over a ``[B, N]`` loss is each sample's for all its agents.

    Raises:
        ValueError: ``tensor`` has more non-singleton dimensions than the loss (as torchrl's).
        RuntimeError: the shapes cannot be matched otherwise (``torch.Tensor.expand``'s error).

    Examples:
        >>> import torch
        >>> expand_like(torch.tensor([[1.0], [2.0]]), (2, 3)).tolist()
        [[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]
    """
    ndim = len(shape)
    while tensor.ndim > ndim and tensor.shape[-1] == 1:
        tensor = tensor.squeeze(-1)
    if tensor.ndim > ndim:
        raise ValueError(
            f"A mask or weight of shape {tuple(tensor.shape)} cannot be applied to a loss of "
            f"shape {tuple(shape)}: the mask has more non-singleton dimensions than the loss"
        )
    if tensor.ndim < ndim:
        tensor = tensor.reshape(tensor.shape + (1,) * (ndim - tensor.ndim))
    return tensor.expand(shape)
