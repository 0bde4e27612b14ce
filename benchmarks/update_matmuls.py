"""The matrix products an update runs, recorded once and replayed alone.

``record_matmuls(fn)`` runs ``fn`` under a ``TorchDispatchMode`` and keeps every ``mm``,
``bmm``, ``baddbmm`` and ``addmm`` it dispatches, forward and backward, with its operands'
shapes and strides; ``replay(calls)`` returns a function that runs the same products, in the
same order, on fresh tensors of those shapes and strides and nothing else. Timing it against
the update in alternating rounds splits the update into its products and everything else
(elementwise kernels, autograd, dispatch, the optimiser), and says how far the products
alone sit from the FLOP floor at these shapes. ``flops(calls)`` counts the products' FLOPs
(``2 m k n`` each, batched products times their batch), exactly, from the recorded shapes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

_aten = torch.ops.aten
MATMULS = frozenset(
    {_aten.mm.default, _aten.bmm.default, _aten.baddbmm.default, _aten.addmm.default}
)

Call = tuple[Any, list[Any], dict[str, Any]]


class _Recorder(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.calls: list[Call] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in MATMULS:
            spec = [
                (tuple(a.shape), a.stride(), a.dtype) if isinstance(a, torch.Tensor) else a
                for a in args
            ]
            self.calls.append((func, spec, dict(kwargs)))
        return func(*args, **kwargs)


def record_matmuls(fn: Callable[[], Any]) -> list[Call]:
    """Every matrix product ``fn()`` dispatches (forward and backward), in order."""
    recorder = _Recorder()
    with recorder:
        fn()
    return recorder.calls


def _tensor(shape: tuple[int, ...], stride: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    size = 1 + sum((n - 1) * s for n, s in zip(shape, stride, strict=True))
    return torch.randn(size, dtype=dtype).as_strided(shape, stride)


def replay(calls: list[Call]) -> Callable[[], None]:
    """A function running ``calls``' products, in order, on fresh operands of their layouts."""
    prepared = [
        (func, [_tensor(*a) if isinstance(a, tuple) else a for a in spec], kwargs)
        for func, spec, kwargs in calls
    ]

    def run() -> None:
        for func, args, kwargs in prepared:
            func(*args, **kwargs)

    return run


def flops(calls: list[Call]) -> int:
    """The FLOPs of ``calls``' products: ``2 m k n`` for each ``(m, k) @ (k, n)``, times the
    batch of a batched product (``addmm`` and ``baddbmm``'s added input is not counted)."""
    total = 0
    for func, spec, _ in calls:
        operands = [a for a in spec if isinstance(a, tuple)]
        if func in (_aten.addmm.default, _aten.baddbmm.default):
            operands = operands[1:]  # the input added to the product
        (left, _, _), (right, _, _) = operands[:2]
        total += 2 * math.prod(left) * right[-1]
    return total
