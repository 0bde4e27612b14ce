"""``torch.optim.Adam(fused=True)``'s step and ``zero_grad``, without their Python wrappers.

An update's Adam step is two fused kernels (one per parameter group), about 0.05 ms of work
on CPU; ``Adam.step`` spends several times that in Python around them (the step and profiler
wrappers, ``_init_group``'s per-parameter checks, grouping the tensors by device and dtype).
:func:`fused_adam_step` makes exactly the calls ``Adam.step`` makes for a plain fused Adam,
``torch._foreach_add_`` on the step counters and ``torch._fused_adam_`` on each group's
parameters, gradients and moments, in the same order and with the same arguments, so the
parameters and the optimiser's state come out bit for bit the same
(``tests/test_optim.py``). Anything it does not cover (hooks, a learning-rate scheduler's
patched ``step``, AMSGrad, ``maximize``, tensor learning rates, mixed devices or dtypes, a
parameter whose state is not initialised yet) is left to ``Adam.step`` itself.
"""

from __future__ import annotations

import torch
from torch.optim import Adam
from torch.optim import optimizer as _optimizer

__all__ = ["fused_adam_step", "zero_grad"]


def _plain_fused(opt: torch.optim.Optimizer) -> bool:
    """Whether ``opt`` is a fused Adam whose ``step`` is exactly its two kernel calls."""
    if type(opt) is not Adam or "step" in opt.__dict__:  # a scheduler patches the instance
        return False
    if opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks:
        return False
    if _optimizer._global_optimizer_pre_hooks or _optimizer._global_optimizer_post_hooks:
        return False
    if getattr(opt, "grad_scale", None) is not None or getattr(opt, "found_inf", None) is not None:
        return False
    return all(
        group["fused"]
        and not group["amsgrad"]
        and not group["maximize"]
        and not group["capturable"]
        and not group["differentiable"]
        and not group.get("decoupled_weight_decay", False)
        and not isinstance(group["lr"], torch.Tensor)
        for group in opt.param_groups
    )


def fused_adam_step(opt: torch.optim.Optimizer) -> bool:
    """Take ``opt``'s step with the fused kernels directly; ``False`` (nothing done) where
    ``opt.step()`` must take it instead."""
    if not _plain_fused(opt):
        return False
    plan = []
    for group in opt.param_groups:
        params = [p for p in group["params"] if p.grad is not None]
        if not params:
            continue
        states = [opt.state.get(p) for p in params]
        first = params[0]
        if any(not s for s in states) or any(
            p.device != first.device or p.dtype != first.dtype or p.grad.is_sparse for p in params
        ):
            return False  # lazily initialised state, or tensors Adam groups: its own step
        plan.append((group, params, states))
    with torch.no_grad():
        for group, params, states in plan:
            beta1, beta2 = group["betas"]
            steps = [s["step"] for s in states]
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(
                params,
                [p.grad for p in params],
                [s["exp_avg"] for s in states],
                [s["exp_avg_sq"] for s in states],
                [],
                steps,
                amsgrad=False,
                lr=group["lr"],
                beta1=float(beta1),
                beta2=float(beta2),
                weight_decay=group["weight_decay"],
                eps=group["eps"],
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )
    return True


def zero_grad(opt: torch.optim.Optimizer) -> None:
    """``opt.zero_grad(set_to_none=True)``: every parameter's ``grad`` set to ``None``."""
    for group in opt.param_groups:
        for p in group["params"]:
            p.grad = None
