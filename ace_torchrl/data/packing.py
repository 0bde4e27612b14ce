"""Store each transition as one flat row: one gather per minibatch instead of one per key.

A replay buffer samples by indexing every leaf of its storage; a MADDPG transition has about
ten leaves, and at batch 1024 those gathers cost ~1 ms per update. :class:`PackTransitions`
is a TorchRL replay-buffer transform: ``extend`` packs every leaf into one float32 row
(float64 when a leaf is float64; ``inv``), ``sample`` unpacks the gathered rows back into
the original keys, shapes and dtypes as views (``forward``). The buffer, its sampler and its state mechanisms are
untouched.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.transforms import Transform

__all__ = ["PackTransitions"]


def _wide_int(dtype: torch.dtype) -> bool:
    """An integer dtype with values float32 cannot hold exactly (beyond 2**24)."""
    return not dtype.is_floating_point and dtype != torch.bool and dtype.itemsize > 2


class PackTransitions(Transform):
    """Pack a tensordict's leaves into ``packed_key`` (float32 rows) and back.

    The layout (keys, trailing shapes, dtypes) is learned from the first ``extend`` and kept
    in the transform's state (``state_dict``), so a buffer restored with ``loads`` or
    ``load_state_dict`` unpacks correctly; every later ``extend`` must have the same leaves.
    The rows are float32, or float64 when a leaf is float64, so every float leaf round-trips
    exactly. Integer leaves do while they fit the row's mantissa (2**24 for float32 rows:
    phases, step counts); a larger one is refused, and so are complex leaves. Boolean leaves
    (done flags) are stored as bits, 24 to a float, exactly. Only tensor leaves are stored:
    non-tensor data (``NonTensorData``, e.g. strings) is not, and a buffer's ``"index"`` is
    left to the buffer.

    Args:
        packed_key: where the packed row lives in the storage.

    Keyword Args:
        zeros: ``{key: mask}``, entries of a leaf that are zero by construction (``mask`` is
            ``True`` where an entry is real, over the leaf's trailing shape), e.g. the
            padding of the joint observations (:meth:`JointLayout.padding_masks`). They are not
            stored; unpacking restores them as zeros. Extending with a non-zero value there
            is refused.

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
        >>> rb.storage._storage["packed"].shape  # 6 floats of obs, 1 of flag bits
        torch.Size([10, 7])
        >>> sample = rb.sample()
        >>> sample["obs"].shape, sample["next", "done"].dtype
        (torch.Size([4, 3, 2]), torch.bool)
    """

    BITS = 24  #: booleans per float32 (exact integers up to 2**24)

    def __init__(
        self,
        packed_key: NestedKey = "packed",
        *,
        zeros: dict[NestedKey, torch.Tensor] | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.packed_key = packed_key
        self._zeros = {
            unravel_key(k): torch.as_tensor(m, dtype=torch.bool) for k, m in (zeros or {}).items()
        }
        self._layout: list[tuple[NestedKey, tuple[int, ...], torch.dtype]] | None = None
        # nested tensordicts with batch dims of their own (a TorchRL group's [B, n_agents])
        self._groups: list[tuple[NestedKey, tuple[int, ...]]] = []
        self._bitpack = True  # False: a state saved before bit-packing (one float per flag)
        self._row_dtype = torch.float32  # float64 when a leaf is (learned with the layout)

    def _learn(self, td: TensorDictBase) -> None:
        ndim = td.batch_dims
        layout = [
            (key, tuple(value.shape[ndim:]), value.dtype)
            for key, value in td.items(include_nested=True, leaves_only=True)
        ]
        for key, _, dtype in layout:
            if dtype.is_complex:
                raise TypeError(
                    f"PackTransitions: {key!r} is {dtype}, which a real row cannot hold; "
                    "store it without PackTransitions"
                )
        self._groups = sorted(  # parents first: each is made inside the one above it
            (
                (key, tuple(value.batch_size[ndim:]))
                for key, value in td.items(include_nested=True)
                if isinstance(value, TensorDictBase) and value.batch_dims > ndim
            ),
            key=lambda group: len(unravel_key(group[0])) if isinstance(group[0], tuple) else 1,
        )
        wide = any(dtype == torch.float64 for _, _, dtype in layout)
        self._row_dtype = torch.float64 if wide else torch.float32
        self._layout = layout
        for key, mask in self._zeros.items():
            shape = next((sh for k, sh, _ in self._layout if unravel_key(k) == key), None)
            if shape is None or tuple(mask.shape) != shape:
                raise ValueError(
                    f"PackTransitions: zeros[{key!r}] has shape {tuple(mask.shape)}, the leaf "
                    f"{'is missing' if shape is None else f'has {shape}'}"
                )

    def _real(self, key: NestedKey) -> torch.Tensor | None:
        """Flat indices of the stored entries of a leaf with a zeros mask (else ``None``)."""
        mask = self._zeros.get(unravel_key(key))
        return None if mask is None else mask.reshape(-1).nonzero().squeeze(-1)

    def _sizes(self) -> tuple[list[int], int]:
        """Stored floats of each non-boolean leaf, and the number of boolean entries."""
        sizes, bits = [], 0
        for key, shape, dtype in self._layout or []:
            if dtype == torch.bool and self._bitpack:
                bits += math.prod(shape)
                sizes.append(0)
            else:
                real = self._real(key)
                sizes.append(math.prod(shape) if real is None else int(real.numel()))
        return sizes, bits

    @property
    def width(self) -> int:
        """Floats per packed row (0 before the first ``extend``)."""
        sizes, bits = self._sizes()
        return sum(sizes) + math.ceil(bits / self.BITS)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # "index" is a buffer's slot (a batch sampled from another buffer carries it): never
        # packed, so that this buffer's own index reaches its reads (unless an old layout has it)
        if self._layout is None:
            self._learn(tensordict.exclude("index"))
        if not any(unravel_key(k) == "index" for k, _, _ in self._layout):
            tensordict = tensordict.exclude("index")
        lead = tensordict.batch_size
        self._check_keys(tensordict)
        parts, flags = [], []
        for key, shape, dtype in self._layout:
            value = tensordict.get(key)
            if tuple(value.shape[len(lead) :]) != shape:
                raise ValueError(
                    f"PackTransitions: {key!r} has shape {tuple(value.shape)}, the layout says {shape}"
                )
            if value.dtype != dtype:  # a float in an int leaf was truncated, and a non-bool
                raise TypeError(  # flag's bits spilled into its neighbours' words
                    f"PackTransitions: {key!r} is {value.dtype}, the layout (learned from the "
                    f"first extend) says {dtype}; cast it before extending"
                )
            flat = value.reshape(*lead, -1)
            if dtype == torch.bool and self._bitpack:
                flags.append(flat)
                continue
            real = self._real(key)
            if real is not None:
                mask = self._zeros[unravel_key(key)].reshape(-1)
                if flat[..., ~mask].any():
                    raise ValueError(
                        f"PackTransitions: {key!r} is non-zero where its zeros mask says zero"
                    )
                flat = flat.index_select(-1, real.to(flat.device))
            exact = 2**53 if self._row_dtype == torch.float64 else 2**24
            if _wide_int(dtype) and flat.numel() and flat.abs().max() > exact:
                raise ValueError(
                    f"PackTransitions: {key!r} holds an integer beyond {exact}, which a "
                    f"{self._row_dtype} row cannot hold exactly; store it without "
                    "PackTransitions"
                )
            parts.append(flat.to(self._row_dtype))
        if flags:
            parts.append(self._pack_bits(torch.cat(flags, dim=-1)))
        packed = torch.cat(parts, dim=-1)
        return TensorDict({self.packed_key: packed}, batch_size=lead, device=tensordict.device)

    def _check_keys(self, tensordict: TensorDictBase) -> None:
        """Refuse leaves that the first ``extend``'s layout does not have, or lacks: they
        would be silently dropped, or fail deep in the packing."""
        have = {unravel_key(k) for k in tensordict.keys(include_nested=True, leaves_only=True)}
        want = {unravel_key(k) for k, _, _ in self._layout}
        if have != want:
            extra, missing = sorted(have - want, key=str), sorted(want - have, key=str)
            raise KeyError(
                "PackTransitions: every extend must have the leaves of the first one"
                + (f"; new: {extra}" if extra else "")
                + (f"; missing: {missing}" if missing else "")
            )

    def _pack_bits(self, bits: torch.Tensor) -> torch.Tensor:
        n = bits.shape[-1]
        cols = math.ceil(n / self.BITS)
        padded = torch.nn.functional.pad(bits.to(torch.int32), (0, cols * self.BITS - n))
        weights = 1 << torch.arange(self.BITS, dtype=torch.int32, device=bits.device)
        words = (padded.reshape(*bits.shape[:-1], cols, self.BITS) * weights).sum(-1)
        return words.to(self._row_dtype)  # < 2**24: exact

    def _unpack_bits(self, words: torch.Tensor, n: int) -> torch.Tensor:
        shifts = torch.arange(self.BITS, dtype=torch.int32, device=words.device)
        bits = (words.to(torch.int32).unsqueeze(-1) >> shifts) & 1
        return bits.reshape(*words.shape[:-1], -1)[..., :n].bool()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        packed = tensordict.get(self.packed_key)
        lead = packed.shape[:-1]
        out = tensordict.exclude(self.packed_key)
        sizes, n_bits = self._sizes()
        start = sum(sizes)
        bits = self._unpack_bits(packed[..., start:], n_bits) if n_bits else None
        for key, dims in self._groups:  # their batch dims, as they were stored
            out.set(key, TensorDict({}, batch_size=(*lead, *dims), device=out.device))
        start, bit = 0, 0
        for (key, shape, dtype), size in zip(self._layout, sizes, strict=True):
            numel = math.prod(shape)
            if dtype == torch.bool and self._bitpack:
                value = bits[..., bit : bit + numel].reshape((*lead, *shape))
                bit += numel
            else:
                value = packed[..., start : start + size]
                real = self._real(key)
                if real is not None:
                    full = value.new_zeros(*lead, numel)
                    full[..., real.to(full.device)] = value
                    value = full
                value = value.reshape((*lead, *shape))
                if dtype == torch.bool:
                    value = value > 0.5
                elif dtype != packed.dtype:
                    value = value.to(dtype)
            out.set(key, value)
            start += size
        return out

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def get_extra_state(self) -> dict[str, Any]:
        return {
            "layout": self._layout,
            "packed_key": self.packed_key,
            "zeros": dict(self._zeros),
            "row_dtype": self._row_dtype,
            "groups": list(self._groups),
            "version": 4,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self._bitpack = state.get("version", 1) >= 2  # earlier states: one float per flag
        self._layout = state["layout"]
        self.packed_key = state["packed_key"]
        self._zeros = dict(state.get("zeros", {}))
        self._row_dtype = state.get("row_dtype", torch.float32)  # earlier states: float32
        self._groups = list(state.get("groups", []))  # earlier states: the root's batch only
