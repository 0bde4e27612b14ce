"""Batched products with few output features, laid out for CPU GEMM kernels.

``torch.baddbmm(b, x, w)`` with ``x`` ``[n, B, K]`` and a thin ``w`` ``[n, K, N]`` (an MLP's
output layer: ``N`` is 1 for a critic, 2 for a 2-D action) runs at 3-5 GFLOP/s on CPU,
against 130-150 for the hidden layers of the same update: the GEMM kernels handle a
``[B, K] @ [K, N]`` product with a tiny ``N`` badly, in the forward and in both of its
backward products. The same values computed as the transposed product
``(w^T @ x^T)^T``, which has a wide output, run 2-5x faster, and so does each gradient written
in its own best form (:class:`ThinBaddbmm`). On the paper-scale update (batch 1024, six
agents) this took about 2.8 ms off the eager update's 26.7 ms (paired median over 12
alternating rounds in one process, 2026-12-21).
"""

from __future__ import annotations

import torch

__all__ = ["THIN_FEATURES", "ThinBaddbmm", "is_thin"]

#: Output sizes up to this use :class:`ThinBaddbmm` (the crossover measured on CPU was ~16).
THIN_FEATURES = 8


class ThinBaddbmm(torch.autograd.Function):
    """``b + x @ w`` for ``x`` ``[n, B, K]``, ``w`` ``[n, K, N]``, ``b`` ``[n, 1, N]``, small ``N``.

    The forward is one ``baddbmm`` of the transposed operands (the output is a
    ``[n, B, N]`` view of a contiguous ``[n, N, B]`` tensor). The backward gives
    ``x``'s gradient as ``g * w^T`` for ``N == 1`` (a broadcast product) and ``g @ w^T``
    otherwise, ``w``'s as ``(g^T @ x)^T`` and ``b``'s as the sum of ``g`` over the batch:
    the gradients of ``torch.baddbmm(b, x, w)`` up to summation order.

    Examples:
        >>> x, w, b = torch.randn(6, 32, 64), torch.randn(6, 64, 1), torch.randn(6, 1, 1)
        >>> torch.allclose(ThinBaddbmm.apply(x, w, b), torch.baddbmm(b, x, w), atol=1e-5)
        True
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, w)
        ctx.bias_shape = b.shape
        return torch.baddbmm(b.transpose(-1, -2), w.transpose(1, 2), x.transpose(1, 2)).transpose(
            1, 2
        )

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, w = ctx.saved_tensors
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            w_t = w.transpose(1, 2)
            grad_x = grad * w_t if w.shape[-1] == 1 else torch.bmm(grad, w_t)
        if ctx.needs_input_grad[1]:
            grad_w = torch.bmm(grad.transpose(1, 2), x).transpose(1, 2)
        if ctx.needs_input_grad[2]:
            grad_b = grad.sum(1, keepdim=True).sum_to_size(ctx.bias_shape)
        return grad_x, grad_w, grad_b


def is_thin(b: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> bool:
    """Whether ``baddbmm(b, x, w)`` is a thin product that :class:`ThinBaddbmm` computes
    (at most :data:`THIN_FEATURES` outputs, a bias broadcast over the batch). Its output is
    then a view, which autograd does not let an in-place op modify."""
    return w.shape[-1] <= THIN_FEATURES and x.dim() == 3 and b.dim() == 3 and b.shape[1] == 1
