"""Every operator an update dispatches, recorded and replayed alone: the update's kernels.

``record_kernels(fn)`` runs ``fn`` under a ``TorchDispatchMode`` and keeps every ATen operator
it dispatches: the forward, the backward, clipping, Adam and the soft update, with products,
elementwise kernels, reductions, copies and views alike. An operand that an earlier operator
produced is recorded as a reference to that output. Any other operand (parameters, Adam's
state, the sampled batch, the storage) is copied once, layout included: shape, strides and
storage offset.

``Replay(calls)`` runs the same operators in the same order. Each operator reads the outputs
of the replayed operators that produced its operands, as in the update, and every output is
dropped after its last use, as the update frees it. No Python model code, TensorDict or
autograd graph runs: what is left is the kernels themselves and one dispatcher call each.
Timing it against the update splits the update into *its kernels* and *the framework around
them*. A replay over the FLOP floor is a floor of its own for any change that keeps these
kernels: only fewer or fused kernels go below it.

Operators that write into a recorded copy (Adam's fused step on the parameters, the soft
update's ``lerp_`` on the targets, ...) change it on every replay. :meth:`Replay.reset` puts
those copies back, outside the timed region, so that repeated replays keep seeing the
recorded values.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves, tree_map

Call = tuple[Any, list[Any], dict[str, Any]]


def _span(tensor: torch.Tensor) -> torch.Tensor:
    """The memory a (possibly strided, expanded or overlapping) tensor reads, flat."""
    size = 1 + sum((n - 1) * s for n, s in zip(tensor.shape, tensor.stride(), strict=True))
    return torch.as_strided(tensor.detach(), (size if tensor.numel() else 0,), (1,))


def _copy(value: Any) -> Any:
    """A tensor's copy with its exact layout (expanded and overlapping views included)."""
    if not isinstance(value, torch.Tensor):
        return value
    return _span(value).clone().as_strided(value.shape, value.stride())


class _Ref:
    """An operand that an earlier operator of the recording produced: its output ``leaf``
    of call ``call`` (a replay passes that operator's replayed output instead)."""

    __slots__ = ("call", "leaf")

    def __init__(self, call: int, leaf: int) -> None:
        self.call, self.leaf = call, leaf


def _leaves(value: Any) -> list[Any]:
    """An operator's outputs (or a list operand) as a flat list, in order."""
    if isinstance(value, (list, tuple)):
        return [leaf for item in value for leaf in _leaves(item)]
    return [value]


def _key(tensor: torch.Tensor) -> tuple:
    return (tensor.data_ptr(), tuple(tensor.shape), tensor.stride(), tensor.dtype)


class _Recorder(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.calls: list[Call] = []
        self._produced: dict[tuple, _Ref] = {}  # the latest operator output at each layout
        self._copies: dict[tuple, torch.Tensor] = {}  # one copy of each outside operand

    def _operand(self, value: Any) -> Any:
        if not isinstance(value, torch.Tensor):
            return value
        key = _key(value)
        ref = self._produced.get(key)
        if ref is not None:
            return ref
        if key not in self._copies:
            self._copies[key] = _copy(value)
        return self._copies[key]

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        operands = tree_map(self._operand, list(args)), tree_map(self._operand, dict(kwargs))
        self.calls.append((func, *operands))
        out = func(*args, **kwargs)
        for leaf, value in enumerate(_leaves(out)):
            if isinstance(value, torch.Tensor):
                self._produced[_key(value)] = _Ref(len(self.calls) - 1, leaf)
        return out


def record_kernels(fn: Callable[[], Any]) -> list[Call]:
    """Every operator ``fn()`` dispatches, in order. An operand an earlier operator produced
    is recorded as a reference to that output; any other is copied (once per tensor)."""
    recorder = _Recorder()
    with recorder:
        fn()
    return recorder.calls


def _written(func, args: list[Any], kwargs: dict[str, Any]) -> list[torch.Tensor]:
    """The tensor operands ``func`` writes into (its schema's mutable arguments)."""
    out = []
    schema = func._schema.arguments
    values = list(args) + [kwargs.get(a.name) for a in schema[len(args) :]]
    for arg, value in zip(schema, values, strict=False):
        if arg.alias_info is not None and arg.alias_info.is_write:
            out += [t for t in tree_leaves(value) if isinstance(t, torch.Tensor)]
    return out


class Replay:
    """``calls``' operators, in order, each on the outputs of the replayed operators that
    produced its operands (as in the recorded run) or on its recorded copies; every output is
    dropped after its last use, as the run frees it. ``Replay(calls)()`` runs it.

    Examples:
        >>> import torch
        >>> w = torch.randn(3, 2, requires_grad=True)
        >>> calls = record_kernels(lambda: (torch.randn(4, 3) @ w).relu().sum().backward())
        >>> run = Replay(calls)
        >>> run(); run.reset()
        >>> len(calls) > 3
        True
    """

    def __init__(self, calls: list[Call]) -> None:
        self.calls = calls
        last: dict[tuple[int, int], int] = {}
        # per call: where its produced operands go (argument, item of a list argument)
        self._slots: list[list[tuple[Any, int | None, tuple[int, int]]]] = []
        for i, (_, args, kwargs) in enumerate(calls):
            slots = []
            for where, value in [*enumerate(args), *kwargs.items()]:
                items = value if isinstance(value, (list, tuple)) else [value]
                for j, item in enumerate(items):
                    if isinstance(item, _Ref):
                        ref = (item.call, item.leaf)
                        slots.append((where, j if items is value else None, ref))
                        last[ref] = i
            self._slots.append(slots)
        self._drop: list[list[tuple[int, int]]] = [[] for _ in calls]
        for ref, i in last.items():
            self._drop[i].append(ref)
        self._used = set(last)
        written = {id(t): t for c in calls for t in _written(*c)}
        self._pristine = [(_span(t), _span(t).clone()) for t in written.values()]

    def __call__(self) -> None:
        outputs: dict[tuple[int, int], torch.Tensor] = {}
        used = self._used
        with torch.no_grad():
            for i, ((func, args, kwargs), slots) in enumerate(
                zip(self.calls, self._slots, strict=True)
            ):
                if slots:
                    args, kwargs = list(args), dict(kwargs)
                    copied: set = set()
                    for where, j, ref in slots:
                        box = args if isinstance(where, int) else kwargs
                        if j is None:
                            box[where] = outputs[ref]
                        else:
                            if where not in copied:
                                box[where] = list(box[where])
                                copied.add(where)
                            box[where][j] = outputs[ref]
                out = func(*args, **kwargs)
                if isinstance(out, torch.Tensor):
                    if (i, 0) in used:
                        outputs[(i, 0)] = out
                elif out is not None:
                    for leaf, value in enumerate(_leaves(out)):
                        if (i, leaf) in used:
                            outputs[(i, leaf)] = value
                for ref in self._drop[i]:
                    del outputs[ref]

    def reset(self) -> None:
        """Put back every recorded copy a replay writes into."""
        with torch.no_grad():
            for tensor, pristine in self._pristine:
                tensor.copy_(pristine)
