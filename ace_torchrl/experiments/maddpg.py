"""MADDPG for both teams at once, built from TorchRL's pieces.

One :class:`~torchrl.objectives.DDPGLoss` over the joint layout updates every agent of both
teams in one step: its actor is :class:`~ace_torchrl.modules.JointActor` (per-agent
deterministic actors, evaluated together), its critic :class:`~ace_torchrl.modules.JointCritic`
(per-agent centralised critics over all agents' observations and actions). ``DDPGLoss``'s
own machinery then gives MADDPG exactly:

* critic ``i`` regresses on ``r_i + gamma * Q'_i(o', mu'_1(o'_1), ..., mu'_N(o'_N))``: the
  target computation runs every team's target actor on the next observations;
* actor ``i`` follows ``grad Q_i(o, a_1, ..., mu_i(o_i), ..., a_N)``, the other agents'
  actions as stored in the replay buffer (``("joint", "behaviour_action")``);
* target actors and target critics follow by ``SoftUpdate``.

With Adaptive Weighting the ``DDPGLoss`` is wrapped in an
:class:`~ace_torchrl.objectives.AdaptiveWeightingLoss` with one benchmark per team.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule
from torchrl.objectives import ValueEstimators

from ace_torchrl.experiments._optim import fused_adam_step, zero_grad
from ace_torchrl.modules import (
    JOINT,
    JointActor,
    JointCritic,
    JointDDPGLoss,
    JointLayout,
    JointPolicy,
    JointSoftUpdate,
)
from ace_torchrl.objectives import AdaptiveWeightingLoss, TeamRewardBenchmarks
from ace_torchrl.objectives.adaptive_weighting import AW_OUT_KEYS

__all__ = ["MADDPG", "NonFiniteError"]


class NonFiniteError(FloatingPointError):
    """A loss, a gradient or a reward became NaN or infinite; ``what`` names which."""

    def __init__(self, what: str, value: float) -> None:
        self.what = what
        self.value = value
        kind = "nan" if value != value else "inf"
        super().__init__(f"{what} became {kind}")


#: The scalar entries of a loss output worth logging: the AW loss's outputs, a superset of
#: plain DDPG's two losses (DDPGLoss's other outputs are per-sample tensors).
LOG_KEYS = AW_OUT_KEYS  # (the class's out_keys is a property once one is built)


class MADDPG:
    """Actors, centralised critics, their targets, the loss and the optimisers of both teams.

    Args:
        env: a multi-agent TorchRL env (``make_tag_env``'s); groups, sizes and bounds are
            read from its specs.

    Keyword Args:
        num_cells: hidden sizes of every actor and critic.
        share_params: one parameter set per team instead of per agent.
        lr_actor, lr_critic: Adam learning rates.
        gamma: discount. tau: soft-update rate. max_grad_norm: gradient clipping, one
            total norm over all the actors' gradients (every agent of every team) and one
            over all the critics', as ``clip_grad_norm_`` on each optimiser group
            (``openai/maddpg`` clips each variable of each agent on its own); ``None`` or
            0: none.
        actor_reg: weight of MADDPG's actor regulariser, the mean square of the actors'
            pre-``tanh`` outputs (``openai/maddpg``: 1e-3); it keeps the deterministic actors
            out of ``tanh`` saturation at lr 1e-2.
        adaptive_weighting: ``None``, or the :class:`AdaptiveWeightingLoss` options
            (``mode``, ``m``, ``max_duration``) to wrap the loss with.
        prioritized: read TorchRL's ``priority_weight`` (importance weights of a
            prioritized buffer) in the loss.
        compile: compute the update's losses with ``torch.compile``
            (:class:`~ace_torchrl.modules.JointDDPGLoss`'s ``compile``); without AW only.
        device: where the networks live.

    Examples:
        >>> from ace_torchrl.envs import make_tag_env
        >>> env = make_tag_env("vmas", num_envs=8, seed=0)
        >>> agent = MADDPG(env, num_cells=(16, 16))
        >>> agent.layout.n_agents, agent.critic.layout.critic_in_features
        (6, 150)
        >>> td = agent.policy(env.reset())
        >>> td["adversary", "action"].shape
        torch.Size([8, 3, 2])
    """

    def __init__(
        self,
        env,
        *,
        num_cells: Sequence[int] = (64, 64),
        share_params: bool = False,
        lr_actor: float = 1e-2,
        lr_critic: float = 1e-2,
        gamma: float = 0.95,
        tau: float = 0.01,
        max_grad_norm: float | None = 0.5,
        actor_reg: float = 1e-3,
        adaptive_weighting: dict[str, Any] | None = None,
        prioritized: bool = False,
        compile: bool = False,
        device: str | torch.device = "cpu",
    ) -> None:
        self.layout = JointLayout.from_env(env)
        self.device = torch.device(device)
        self.num_cells = tuple(num_cells)
        self.share_params = share_params
        self.lr_actor, self.lr_critic = lr_actor, lr_critic
        self.max_grad_norm = max_grad_norm or None
        self.actor_reg = actor_reg
        self.actor = JointActor(self.layout, num_cells=num_cells, share_params=share_params).to(
            self.device
        )
        self.critic = JointCritic(self.layout, num_cells=num_cells, share_params=share_params).to(
            self.device
        )
        # TorchRL's DDPGLoss and SoftUpdate, computed directly on the joint tensors
        self.ddpg = JointDDPGLoss(
            self.actor,
            self.critic,
            delay_actor=True,
            delay_value=True,
            use_prioritized_weights=prioritized,
            compile=compile,
        )
        self.ddpg.set_keys(
            state_action_value=(JOINT, "state_action_value"),
            reward=(JOINT, "reward"),
            done=(JOINT, "done"),
            terminated=(JOINT, "terminated"),
        )
        self.ddpg.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        self.updater = JointSoftUpdate(self.ddpg, tau=tau)
        self.aw: AdaptiveWeightingLoss | None = None
        self.loss = self.ddpg
        if adaptive_weighting is not None:
            options = dict(adaptive_weighting)
            benchmark = TeamRewardBenchmarks(  # of the loss's step reward; Run sets its own
                self.layout.sizes, m=options.pop("m", 100), reward="step"
            )
            self.aw = AdaptiveWeightingLoss(self.ddpg, benchmark=benchmark, **options)
            self.loss = self.aw
        weighted = [
            n
            for n, on in (
                ("adaptive_weighting", adaptive_weighting is not None),
                ("prioritized", prioritized),
            )
            if on
        ]
        if compile and weighted:
            warnings.warn(  # JointDDPGLoss takes the compiled path only without weights
                "MADDPG(compile=True): the compiled update has no per-sample weights, so "
                f"with {' and '.join(weighted)} every update runs eager (the same losses)",
                stacklevel=2,
            )
        self.policy = JointPolicy(self.actor)
        self.make_optimizers()

    # ------------------------------------------------------------------- parameters
    @property
    def actor_params(self) -> list[torch.nn.Parameter]:
        return list(self.actor.parameters())

    @property
    def critic_params(self) -> list[torch.nn.Parameter]:
        return list(self.critic.parameters())

    def make_optimizers(self) -> None:
        """A fresh Adam: one parameter group for the actors, one for the critics.

        The fused implementation (one kernel for every parameter) is 3x faster here than
        the ``foreach`` one; the result is the same algorithm.
        """
        self.optimizer = torch.optim.Adam(
            [
                {"params": self.actor_params, "lr": self.lr_actor, "name": "actors"},
                {"params": self.critic_params, "lr": self.lr_critic, "name": "critics"},
            ],
            fused=True,
        )

    def reset_networks(self) -> None:
        """Re-initialise every actor and critic, and set the targets equal to them."""
        self.actor.reset_parameters()
        self.critic.reset_parameters()
        with torch.no_grad():
            for online, target in (
                (self.ddpg.actor_network_params, self.ddpg.target_actor_network_params),
                (self.ddpg.value_network_params, self.ddpg.target_value_network_params),
            ):
                for key, value in online.items(True, True):
                    target.get(key).data.copy_(value.data)

    # ------------------------------------------------------------------ exploration
    def exploration_policy(
        self,
        env,
        *,
        kind: str = "gaussian",
        sigma_init: float = 0.9,
        sigma_end: float = 0.1,
        annealing_frames: int = 1_000_000,
    ) -> tuple[TensorDictSequential, list[torch.nn.Module]]:
        """The collector's policy: the joint actor plus TorchRL noise on each group's action.

        Returns the policy and its noise modules (``.step(frames)`` anneals them).
        """
        noise: list[torch.nn.Module] = []
        for group in self.layout.groups:
            spec = env.full_action_spec[group, "action"]
            if kind == "gaussian":
                module = AdditiveGaussianModule(
                    spec=spec,
                    sigma_init=sigma_init,
                    sigma_end=sigma_end,
                    annealing_num_steps=max(1, annealing_frames),
                    action_key=(group, "action"),
                    safe=True,
                    device=self.device,
                )
            elif kind == "ou":
                module = OrnsteinUhlenbeckProcessModule(
                    spec=spec,
                    eps_init=sigma_init,
                    eps_end=sigma_end,
                    annealing_num_steps=max(1, annealing_frames),
                    action_key=(group, "action"),
                    is_init_key="is_init",
                    device=self.device,
                )
            else:
                raise ValueError(f"noise must be 'gaussian' or 'ou', got {kind!r}")
            noise.append(module)
        return TensorDictSequential(self.policy, *noise), noise

    # ------------------------------------------------------------------------ update
    def update(self, sample: TensorDictBase) -> TensorDictBase:
        """One MADDPG step for every agent: critic and actor losses, Adam, soft update.

        Returns the loss output (``loss_*``, AW diagnostics, per-sample ``td_error``).
        """
        sample.set((JOINT, "behaviour_action"), sample.get((JOINT, "action")))
        out = self.loss(sample)
        loss = out.get("loss_actor") + out.get("loss_value")
        if not math.isfinite(loss.item()):  # one check for both losses; then which
            for key in ("loss_value", "loss_actor"):
                value = out.get(key).item()
                if not math.isfinite(value):
                    raise NonFiniteError(key, value)
        if self.actor_reg:
            # MADDPG's 1e-3 * mean(pre-tanh output^2): the actor's last call was the one
            # inside loss_actor (online parameters, the sampled observations)
            reg = self.actor.last_preactivation.pow(2).mean()
            out.set("actor_reg", reg.detach())
            loss = loss + self.actor_reg * reg
        zero_grad(self.optimizer)  # zero_grad(set_to_none=True)
        loss.backward()
        self._clip_gradients()
        if not fused_adam_step(self.optimizer):  # Adam.step's own kernel calls, directly
            self.optimizer.step()
        self.updater.step()
        return out

    def _clip_gradients(self) -> None:
        """Check, then clip, the actors' and the critics' gradients, each group on its own.

        Per group this is exactly ``torch.nn.utils.get_total_norm(grads, foreach=True)`` and
        ``clip_grads_with_norm_(params, max_grad_norm, norm, foreach=True)``: the same
        per-tensor norms, the same total and the same scaling. Both groups share one
        ``_foreach_norm`` call and one finiteness check, which halves the calls of the
        update's fixed cost that clipping takes. A non-finite norm raises
        :class:`NonFiniteError` before any gradient or parameter is touched.
        """
        groups = [
            [p.grad for p in group["params"] if p.grad is not None]
            for group in self.optimizer.param_groups
        ]
        flat = [g for grads in groups for g in grads]
        norms = torch._foreach_norm(flat, 2.0) if flat else []  # (no tensors: it raises)
        totals, start = [], 0
        for grads in groups:
            part = norms[start : start + len(grads)]
            start += len(grads)
            totals.append(
                torch.linalg.vector_norm(torch.stack(part), 2.0)
                if part
                else torch.zeros((), device=self.device)  # get_total_norm's for no tensors
            )
        totals = torch.stack(totals)
        for group, total in zip(self.optimizer.param_groups, totals.tolist(), strict=True):
            if not math.isfinite(total):
                raise NonFiniteError(f"the gradient of the {group['name']}", total)
        if self.max_grad_norm is not None:
            coefs = torch.clamp(float(self.max_grad_norm) / (totals + 1e-6), max=1.0)
            for grads, coef in zip(groups, coefs.unbind(), strict=True):
                if grads:  # a group without gradients (one loss backpropagated) is left alone
                    torch._foreach_mul_(grads, coef)

    # ------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load :meth:`state_dict`'s output in place. (Loading ``agent.loss`` yourself with
        ``assign=True`` would replace its parameters: the optimiser and the soft update,
        TorchRL's ``SoftUpdate`` too, would go on with the old tensors.)"""
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
