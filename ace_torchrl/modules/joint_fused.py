"""MADDPG's two losses as one pure tensor function, laid out for ``torch.compile`` on CPU.

:func:`joint_losses` computes exactly what :class:`~ace_torchrl.modules.JointDDPGLoss`'s
direct path computes (TD(0) critic regression, ``-Q_i`` actor loss with the other agents'
stored actions), from the sampled tensors and the parameter tensors. It differs only in how
the work is laid out, so that inductor can fuse it:

* activations are *feature-major*, ``[N, features, B]``: every layer is one ``bmm`` over
  the agents whose output is contiguous, so the bias add and the ReLU that follow fuse
  into one pass instead of ``baddbmm``'s broadcast copy plus a ReLU;
* ReLU is :class:`_ReLU`, whose backward reads its output (``g * sign(y)``). With
  ``torch.relu`` the partitioner saves a bool mask for the layers whose weights take no
  gradient (the actor loss's critic pass), and inductor's vectorised bool store ran at
  10.6 ms per ``[6, 64, 1024]`` mask here against 0.4-0.7 ms for eager's whole ReLU
  (torch 2.14, AVX-512; ``benchmarks/inductor_relu.py``); ``g * sign(y)`` equals
  ``threshold_backward`` up to the sign of zeros;
* a layer with few outputs (the critics' value, the 2-D actions; at most
  :data:`~ace_torchrl.modules._thin.THIN_FEATURES`) is a broadcast product and a sum, which
  inductor fuses with its neighbours, forward and backward, instead of a ``bmm`` whose thin
  operand the GEMM kernels handle badly (0.6 ms less per paper-scale update, paired median
  over 12 alternating rounds, 2026-12-21).

The float results are the eager path's up to summation order
(``tests/test_equivalence.py`` compares losses, gradients and parameters after several
updates with TorchRL's generic update). The learning check (``benchmarks/learning_check.py``,
fresh ``ma-d`` runs against ``reports/ablation/``'s 95% intervals) did not pass on
2026-12-17 (RT outside with 3 seeds, every figure with 5), and neither did the unchanged
eager path at two torch threads (``docs/performance.md``). So it is opt-in and no reported
result uses it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ace_torchrl.modules._thin import is_thin
from ace_torchrl.modules.joint import JointActor
from ace_torchrl.modules.joint_critic import JointCritic

__all__ = ["joint_losses"]

Params = Sequence[torch.Tensor]


class _ReLU(torch.autograd.Function):
    """``relu(x)``, saving its output; the backward is ``g * sign(y)``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return grad * torch.sign(y)


def _mlp(
    x: torch.Tensor, weights: Params, biases: Params, slots: torch.Tensor | None
) -> torch.Tensor:
    """A :class:`~ace_torchrl.modules.StackedMLP` on ``[N, in, B]``, giving ``[N, out, B]``."""
    last = len(weights) - 1
    for k, (w, b) in enumerate(zip(weights, biases, strict=True)):
        if slots is not None:
            w, b = w[slots], b[slots]
        if is_thin(b, x, w):  # elementwise, for inductor to fuse: see above
            x = (w.unsqueeze(-1) * x.unsqueeze(2)).sum(1) + b.transpose(1, 2)
        else:
            x = torch.bmm(w.transpose(1, 2), x) + b.transpose(1, 2)
        if k < last:
            x = _ReLU.apply(x)
    return x


def _slots(mlp) -> torch.Tensor | None:
    return mlp.slots if mlp._shared else None


def _actions(
    actor: JointActor, obs: torch.Tensor, weights: Params, biases: Params
) -> tuple[torch.Tensor, torch.Tensor]:
    """Actions ``[B, N, A]`` and their pre-``tanh`` values ``[N, A, B]``."""
    pre = _mlp(obs.permute(1, 2, 0), weights, biases, _slots(actor.mlp))
    y = actor.low + actor.scale * (torch.tanh(pre) + 1) * 0.5
    return y.permute(2, 0, 1), pre


def _first(
    critic: JointCritic,
    obs: torch.Tensor,
    stored: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
) -> torch.Tensor:
    """:meth:`JointCritic.first_layer`, feature-major: ``[N, width, B]``."""
    if critic.first._shared:
        weight, bias = weight[critic.first.slots], bias[critic.first.slots]
    n, width = weight.shape[0], weight.shape[-1]
    ones = obs.new_ones(obs.shape[0], 1)
    x = torch.cat([*critic.real_observations(obs), stored.reshape(obs.shape[0], -1), ones], 1)
    w = torch.cat([weight, bias], dim=1).permute(0, 2, 1).reshape(n * width, -1)
    return torch.mm(w, x.t()).view(n, width, -1)


def _own(
    critic: JointCritic,
    h: torch.Tensor,
    act: torch.Tensor,
    stored: torch.Tensor,
    weight: torch.Tensor,
) -> torch.Tensor:
    """:meth:`JointCritic.own_action_correction`, feature-major."""
    n, a = critic.layout.n_agents, critic.layout.action_dim
    if critic.first._shared:
        weight = weight[critic.first.slots]
    delta = (act - stored).reshape(-1, n, a).permute(1, 2, 0)  # [N, A, B]
    return h + torch.bmm(weight[critic.agents, critic.own_rows].transpose(1, 2), delta)


def _head(critic: JointCritic, h: torch.Tensor, weights: Params, biases: Params) -> torch.Tensor:
    """Values ``[B, N, 1]`` from feature-major first-layer pre-activations."""
    return _mlp(_ReLU.apply(h), weights, biases, _slots(critic.rest)).permute(2, 0, 1)


def joint_losses(
    actor: JointActor,
    critic: JointCritic,
    gamma: torch.Tensor,
    obs: torch.Tensor,
    act: torch.Tensor,
    next_obs: torch.Tensor,
    reward: torch.Tensor,
    terminated: torch.Tensor,
    actor_params: tuple[Params, Params],
    critic_params: tuple[torch.Tensor, torch.Tensor, Params, Params],
    target_actor_params: tuple[Params, Params],
    target_critic_params: tuple[torch.Tensor, torch.Tensor, Params, Params],
) -> tuple[torch.Tensor, ...]:
    """MADDPG's value and actor losses of every agent, with the batch's stored actions.

    ``obs``/``next_obs`` are ``[B, N, D]``, ``act`` ``[B, N, A]`` (the stored actions: the
    other agents' in the actor loss), ``reward``/``terminated`` ``[B, N, 1]``. Parameters
    are laid out as :class:`~ace_torchrl.modules.JointDDPGLoss`'s ``_actor_params`` and
    ``_critic_params`` give them.

    Returns ``(loss_value, loss_actor, preactivation, pred_value, target_value)``: the two
    mean losses, the actor's pre-``tanh`` outputs ``[N, A, B]`` on ``obs`` (for MADDPG's
    regulariser) and the critics' predictions and TD(0) targets ``[B, N]`` (no gradient).
    """
    cw, cb, crw, crb = critic_params
    first = _first(critic, obs, act, cw, cb)
    pred = _head(critic, first, crw, crb).squeeze(-1)
    with torch.no_grad():
        next_act, _ = _actions(actor, next_obs, *target_actor_params)
        tcw, tcb, tcrw, tcrb = target_critic_params
        next_value = _head(critic, _first(critic, next_obs, next_act, tcw, tcb), tcrw, tcrb)
        not_terminated = (~terminated).to(reward.dtype)
        target = (reward + gamma * not_terminated * next_value).squeeze(-1)
    loss_value = (pred - target).pow(2).mean()
    new_act, pre = _actions(actor, obs, *actor_params)
    h = _own(critic, first.detach(), new_act, act, cw.detach())
    q = _head(critic, h, [p.detach() for p in crw], [p.detach() for p in crb])
    loss_actor = -q.mean()
    return loss_value, loss_actor, pre, pred.detach(), target
