"""The wrapped ``DDPGLoss``'s actor loss per sample, and a weighted one reduced as it reduces.

:class:`~ace_torchrl.objectives.AdaptiveWeightingLoss` weighs the actor loss per sample, so
it needs the wrapped loss's actor loss before its reduction, and then the reduction itself:
with unit weights, exactly the wrapped loss's actor loss (its loss mask and priority weights
included).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives import DDPGLoss

from ace_torchrl.compat import expand_like


def per_sample_actor_loss(loss: DDPGLoss, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
    """``loss``'s actor loss, unreduced (its own code, reduction ``"none"``), and its metadata."""
    reduction = loss.reduction
    loss.reduction = "none"
    try:
        return loss.loss_actor(tensordict)
    finally:
        loss.reduction = reduction


def reduce_as(loss: DDPGLoss, weighted: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
    """``weighted`` (the unreduced actor loss, times AW's weights) reduced as ``loss`` reduces
    its own: with unit weights, exactly its actor loss.

    The unreduced loss already holds the loss mask (masked samples are 0) and the priority
    weights; a ``"mean"`` divides by what the wrapped loss divides by, the masked samples'
    priority weights summed (their count without priorities, all samples without a mask).
    """
    reduction = loss.reduction
    if reduction == "none":
        return weighted
    if reduction == "sum":
        return weighted.sum()
    priority = loss._maybe_get_priority_weight(tensordict)
    masks = loss._loss_mask_keys() if hasattr(loss, "_loss_mask_keys") else ()
    if priority is None and all(tensordict.get(k, None) is None for k in masks):
        return weighted.mean()  # the common case, as before: the plain mean
    if hasattr(loss, "_reduce_loss"):  # torchrl >= 0.14: masks and priority weights
        count = loss._reduce_loss(
            torch.ones_like(weighted), tensordict=tensordict, reduction="sum", weights=priority
        )
    else:  # older releases: priority weights only (no masks)
        count = expand_like(priority, weighted.shape).sum()
    total = weighted.sum()
    return total / count.clamp_min(torch.finfo(total.dtype).tiny)
