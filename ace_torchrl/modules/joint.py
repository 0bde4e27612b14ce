"""MADDPG's networks for every agent of every team at once, as TorchRL modules.

MADDPG gives each agent its own deterministic actor and a centralised critic that reads the
observations and actions of *all* agents. Evaluating 6 small MLPs one after the other is
dominated by Python and dispatch overhead; here every layer of all agents is one batched
matrix product (``torch.baddbmm`` over the agent dimension), and both teams live in one
*joint* layout so that one TorchRL ``DDPGLoss`` updates everybody in a single step.

The joint layout (:class:`JointLayout`) puts the agents of all groups side by side:
``("joint", "observation")`` is ``[B, N, D]`` with each observation zero-padded to the largest
``D``, ``("joint", "action")`` is ``[B, N, A]``, and rewards/done flags are ``[B, N, 1]``.

The critic follows MADDPG's actor update exactly: when a batch carries the actions that were
actually taken (``("joint", "behaviour_action")``), critic ``i`` sees agent ``i``'s action
from the key ``("joint", "action")`` (the current policy's, inside ``DDPGLoss.loss_actor``)
and every other agent's from the replay buffer. Without it (the target computation on
``"next"``) all actions come from ``("joint", "action")``: every team's target actor.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from ace_torchrl.modules._thin import ThinBaddbmm, is_thin

__all__ = ["JOINT", "JointActor", "JointLayout", "JointPolicy", "StackedMLP"]

#: The sub-tensordict that holds the joint layout.
JOINT = "joint"


class StackedMLP(nn.Module):
    """``n`` independent MLPs evaluated together: one ``baddbmm`` per layer.

    A layer with few outputs (at most 8: a critic's value, a 2-D action) runs as
    :class:`~ace_torchrl.modules._thin.ThinBaddbmm`, the same product in a form CPU GEMM
    kernels run several times faster.

    Args:
        n: number of MLPs (agents).
        in_features, out_features: sizes of each MLP.

    Keyword Args:
        num_cells: hidden sizes (default ``(64, 64)``, MADDPG's).
        activation: hidden activation class (default ``nn.ReLU``).
        slots: which parameter set each of the ``n`` MLPs uses (``None``: its own). E.g.
            ``[0, 0, 0, 1, 1, 1]`` shares one set per team.

    Input ``[n, B, in_features]``, output ``[n, B, out_features]``.

    Examples:
        >>> net = StackedMLP(6, 10, 2)
        >>> net(torch.zeros(6, 32, 10)).shape
        torch.Size([6, 32, 2])
        >>> shared = StackedMLP(6, 10, 2, slots=[0, 0, 0, 1, 1, 1])
        >>> shared.weights[0].shape
        torch.Size([2, 10, 64])
    """

    def __init__(
        self,
        n: int,
        in_features: int,
        out_features: int,
        *,
        num_cells: Sequence[int] = (64, 64),
        activation: type[nn.Module] = nn.ReLU,
        slots: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        if slots is None:
            slots = list(range(n))
        if len(slots) != n:
            raise ValueError(f"slots must have one entry per MLP ({n}), got {len(slots)}")
        n_sets = max(slots) + 1
        self.n = n
        self.register_buffer(
            "slots", torch.as_tensor(list(slots), dtype=torch.long), persistent=False
        )
        self._shared = n_sets != n or list(slots) != list(range(n))
        sizes = [in_features, *num_cells, out_features]
        self.weights = nn.ParameterList(
            nn.Parameter(torch.empty(n_sets, i, o)) for i, o in itertools.pairwise(sizes)
        )
        self.biases = nn.ParameterList(nn.Parameter(torch.empty(n_sets, 1, o)) for o in sizes[1:])
        self.activation = activation()
        self._relu = activation is nn.ReLU
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``nn.Linear``'s default initialisation, for every MLP."""
        with torch.no_grad():
            for w, b in zip(self.weights, self.biases, strict=True):
                bound = 1.0 / math.sqrt(w.shape[1])
                w.uniform_(-bound, bound)
                b.uniform_(-bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.functional(x, self.weights, self.biases)

    def functional(
        self, x: torch.Tensor, weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor]
    ) -> torch.Tensor:
        """The forward pass with the given parameters (e.g. target or detached copies).

        ``weights`` and ``biases`` are laid out as :attr:`weights` and :attr:`biases`.
        """
        last = len(weights) - 1
        for k, (w, b) in enumerate(zip(weights, biases, strict=True)):
            if self._shared:
                w, b = w[self.slots], b[self.slots]
            thin = is_thin(b, x, w)
            x = ThinBaddbmm.apply(x, w, b) if thin else torch.baddbmm(b, x, w)
            if k < last:
                # in place for ReLU: baddbmm's backward does not need its output (a thin
                # layer's output is a view, which autograd does not let relu_ modify)
                x = torch.relu_(x) if self._relu and not thin else self.activation(x)
        return x


class JointLayout:
    """How the groups of a multi-agent env map onto the joint ``[B, N, ...]`` layout.

    Args:
        groups: ``{group: (n_agents, obs_dim, action_dim)}`` in a fixed order.
        action_low, action_high: the action bounds (scalars, the same for every group).

    Examples:
        >>> layout = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -1.0, 1.0)
        >>> layout.n_agents, layout.obs_dim, layout.critic_in_features
        (6, 24, 150)
    """

    def __init__(
        self,
        groups: dict[str, tuple[int, int, int]],
        action_low: float,
        action_high: float,
    ) -> None:
        self.groups = dict(groups)
        self.sizes = {g: n for g, (n, _, _) in self.groups.items()}
        self.n_agents = sum(self.sizes.values())
        self.obs_dim = max(d for _, d, _ in self.groups.values())
        act_dims = {a for _, _, a in self.groups.values()}
        if len(act_dims) != 1:
            raise ValueError(f"every group must have the same action size, got {sorted(act_dims)}")
        self.action_dim = act_dims.pop()
        self.action_low = float(action_low)
        self.action_high = float(action_high)
        mask = torch.zeros(self.n_agents, self.obs_dim, dtype=torch.bool)
        slots, start = [], 0
        for k, (n, d, _) in enumerate(self.groups.values()):
            mask[start : start + n, :d] = True
            slots += [k] * n
            start += n
        self.obs_mask = mask
        self.team_slots = slots  # group index of each agent
        self.critic_in_features = int(mask.sum()) + self.n_agents * self.action_dim

    @classmethod
    def from_env(cls, env) -> JointLayout:
        """Read the groups, sizes and bounds from a TorchRL multi-agent env's specs.

        The layout has one pair of scalar bounds: every group's action spec must be bounded
        by the same value in every dimension, or a ``ValueError`` names the groups' bounds.
        """
        groups, bounds = {}, {}
        for g in env.full_action_spec.keys():
            n, a = env.full_action_spec[g, "action"].shape[-2:]
            d = env.full_observation_spec[g, "observation"].shape[-1]
            groups[g] = (n, d, a)
            space = env.full_action_spec[g, "action"].space
            bounds[g] = tuple(
                tuple(sorted({float(v) for v in part.reshape(-1).tolist()}))
                for part in (space.low, space.high)
            )
        scalar = all(len(lo) == len(hi) == 1 for lo, hi in bounds.values())
        if not scalar or len(set(bounds.values())) != 1:
            found = ", ".join(f"{g}: low {lo}, high {hi}" for g, (lo, hi) in bounds.items())
            raise ValueError(
                "JointLayout needs the same scalar action bounds for every group and "
                f"dimension, got {found}"
            )
        (low,), (high,) = next(iter(bounds.values()))
        return cls(groups, low, high)

    def joint_observation(self, td: TensorDictBase) -> torch.Tensor:
        """``[..., N, D]`` from the groups' ``(group, "observation")``, zero-padded."""
        parts = []
        for g, (_, d, _) in self.groups.items():
            obs = td.get((g, "observation"))
            if d < self.obs_dim:
                obs = nn.functional.pad(obs, (0, self.obs_dim - d))
            parts.append(obs)
        return torch.cat(parts, dim=-2)

    def padding_masks(self) -> dict[tuple[str, ...], torch.Tensor]:
        """``{key: mask}`` of the joint transitions' observations, ``True`` where real.

        For :class:`~ace_torchrl.data.PackTransitions`'s ``zeros``: a replay buffer then
        stores no padding (``PackTransitions(zeros=layout.padding_masks())``).
        """
        return {
            (JOINT, "observation"): self.obs_mask,
            ("next", JOINT, "observation"): self.obs_mask,
        }

    def split(self, joint: torch.Tensor) -> dict[str, torch.Tensor]:
        """Split a ``[..., N, X]`` tensor back into the groups."""
        return dict(zip(self.groups, joint.split(list(self.sizes.values()), dim=-2), strict=True))

    def joint_transitions(self, batch: TensorDictBase) -> TensorDict:
        """The compact joint transitions a replay buffer needs, from a collector batch.

        Keys: ``("joint", "observation"|"action")`` and ``("next", "joint",
        "observation"|"reward"|"done"|"terminated")``, plus ``"phase"`` when present.
        """
        groups = list(self.groups)
        nxt = batch.get("next")
        joint = {
            "observation": self.joint_observation(batch),
            "action": torch.cat([batch.get((g, "action")) for g in groups], dim=-2),
        }
        joint_next = {
            "observation": self.joint_observation(nxt),
            "reward": torch.cat([nxt.get((g, "reward")) for g in groups], dim=-2),
            "done": torch.cat([nxt.get((g, "done")) for g in groups], dim=-2),
            "terminated": torch.cat([nxt.get((g, "terminated")) for g in groups], dim=-2),
        }
        out = TensorDict(
            {JOINT: joint, "next": {JOINT: joint_next}},
            batch_size=batch.batch_size,
            device=batch.device,
        )
        if "phase" in batch.keys():
            out.set("phase", batch.get("phase"))
        return out


class JointActor(nn.Module):
    """Every agent's deterministic actor: ``[..., N, D]`` observations to ``[..., N, A]`` actions.

    A :class:`StackedMLP` with ``tanh`` outputs mapped onto ``[low, high]``.

    Examples:
        >>> layout = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -1.0, 1.0)
        >>> actor = JointActor(layout)
        >>> actor(torch.zeros(8, 6, 24)).shape
        torch.Size([8, 6, 2])
    """

    def __init__(
        self,
        layout: JointLayout,
        *,
        num_cells: Sequence[int] = (64, 64),
        share_params: bool = False,
    ) -> None:
        super().__init__()
        self.layout = layout
        self.mlp = StackedMLP(
            layout.n_agents,
            layout.obs_dim,
            layout.action_dim,
            num_cells=num_cells,
            slots=layout.team_slots if share_params else None,
        )
        self.register_buffer("low", torch.tensor(layout.action_low), persistent=False)
        self.register_buffer(
            "scale", torch.tensor(layout.action_high - layout.action_low), persistent=False
        )
        # a float, not a buffer: the loss's TensorDictParams would put a buffer in its state
        self._half_scale = 0.5 * (layout.action_high - layout.action_low)
        #: the pre-``tanh`` outputs of the last call (MADDPG's actor regulariser reads them)
        self.last_preactivation: torch.Tensor | None = None

    def reset_parameters(self) -> None:
        """Re-initialise every actor (``nn.Linear``'s default initialisation)."""
        self.mlp.reset_parameters()

    def __getstate__(self) -> dict:
        # the last call's activations, with their autograd graph after a training call
        # (which deepcopy refuses): not the actor's state
        state = super().__getstate__()
        state["last_preactivation"] = None
        return state

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.functional(obs, self.mlp.weights, self.mlp.biases)

    def functional(
        self, obs: torch.Tensor, weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor]
    ) -> torch.Tensor:
        """The actions with the given parameters (laid out as ``mlp.weights``/``mlp.biases``)."""
        lead = obs.shape[:-2]
        # [N, B, D] as a strided view: the first layer's baddbmm reads it as it is, which is
        # the same product as on a contiguous copy without the copy
        x = obs.reshape(-1, *obs.shape[-2:]).transpose(0, 1)
        pre = self.mlp.functional(x, weights, biases)
        self.last_preactivation = pre
        y = torch.tanh(pre).transpose(0, 1)  # [B, N, A]
        # low + scale * (y + 1) * 0.5, the same floats (halving is exact) in fewer tensors
        y = (y + 1).mul_(self._half_scale).add_(self.low)
        return y.reshape(*lead, *y.shape[-2:])


class JointPolicy(TensorDictModuleBase):
    """The collector's policy: group observations in, group actions out, one joint actor.

    Reads ``(group, "observation")`` for every group, runs :class:`JointActor` once and
    writes ``(group, "action")``. Stack TorchRL exploration modules (e.g.
    ``AdditiveGaussianModule(action_key=(group, "action"))``) after it.

    Args:
        actor: the joint actor (shared with the loss: its weights are the trained ones).
        random_groups: groups that act uniformly at random instead (for evaluation pairings).

    Examples:
        >>> layout = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -1.0, 1.0)
        >>> policy = JointPolicy(JointActor(layout), random_groups=["agent"])
        >>> td = TensorDict({"adversary": {"observation": torch.zeros(4, 3, 24)},
        ...                  "agent": {"observation": torch.zeros(4, 3, 22)}}, [4])
        >>> out = policy(td)
        >>> out["adversary", "action"].shape, bool(out["agent", "action"].abs().max() <= 1)
        (torch.Size([4, 3, 2]), True)
    """

    def __init__(self, actor: JointActor, *, random_groups: Sequence[str] = ()) -> None:
        super().__init__()
        self.actor = actor
        layout = actor.layout
        self.layout = layout
        unknown = set(random_groups) - set(layout.groups)
        if unknown:
            raise ValueError(
                f"random_groups {sorted(unknown)} are not groups of {list(layout.groups)}"
            )
        self.random_groups = tuple(random_groups)
        self.in_keys = [(g, "observation") for g in layout.groups]
        self.out_keys = [(g, "action") for g in layout.groups]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = self.layout.split(self.actor(self.layout.joint_observation(tensordict)))
        for g, a in actions.items():
            if g in self.random_groups:
                a = self.layout.action_low + (
                    self.layout.action_high - self.layout.action_low
                ) * torch.rand_like(a)
            tensordict.set((g, "action"), a)
        return tensordict
