"""Every agent's centralised critic on the joint layout (:class:`JointCritic`).

Critic ``i`` reads all agents' real (unpadded) observations and actions. Its first layer is
laid out so that the observation part is one product shared by all critics; see
:mod:`ace_torchrl.modules.joint` for the layout and for how the actor update uses
``("joint", "behaviour_action")``.
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from ace_torchrl.modules.joint import JOINT, JointLayout, StackedMLP

__all__ = ["JointCritic"]


class JointCritic(TensorDictModuleBase):
    """Every agent's centralised critic ``Q_i(o_1..o_N, a_1..a_N)``, evaluated together.

    Reads ``("joint", "observation")``, ``("joint", "action")`` and, when present,
    ``("joint", "behaviour_action")`` (see the module docstring); writes
    ``("joint", "state_action_value")`` ``[B, N, 1]``. Each critic is an MLP over all
    ``layout.critic_in_features`` real inputs (the padding is dropped).

    The first layer is computed without materialising each critic's input: its observation
    part is one matrix product shared by all critics, its action part one more, plus a small
    per-critic correction for the agent's own action when it differs from the stored one.

    Examples:
        >>> from tensordict import TensorDict
        >>> from ace_torchrl.modules import JointLayout
        >>> layout = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -1.0, 1.0)
        >>> critic = JointCritic(layout)
        >>> td = TensorDict({"joint": {"observation": torch.zeros(4, 6, 24),
        ...                            "action": torch.zeros(4, 6, 2)}}, [4])
        >>> critic(td)["joint", "state_action_value"].shape
        torch.Size([4, 6, 1])
    """

    in_keys = [(JOINT, "observation"), (JOINT, "action"), (JOINT, "behaviour_action")]  # noqa: RUF012
    out_keys = [(JOINT, "state_action_value")]  # noqa: RUF012

    def __init__(
        self,
        layout: JointLayout,
        *,
        num_cells: Sequence[int] = (64, 64),
        share_params: bool = False,
    ) -> None:
        super().__init__()
        if len(num_cells) < 1:
            raise ValueError("num_cells must hold at least one hidden size")
        self.layout = layout
        n, a = layout.n_agents, layout.action_dim
        slots = layout.team_slots if share_params else list(range(n))
        self.first = StackedMLP(
            n, layout.critic_in_features, num_cells[0], num_cells=(), slots=slots
        )
        self.rest = StackedMLP(n, num_cells[0], 1, num_cells=tuple(num_cells[1:]), slots=slots)
        self.n_obs = int(layout.obs_mask.sum())
        # flat positions of the real (unpadded) observation entries in [N * D]: the
        # reference real_observations is tested against (a buffer, so in the loss's state)
        self.register_buffer(
            "obs_index", layout.obs_mask.reshape(-1).nonzero().squeeze(-1), persistent=False
        )
        # the same entries group by group: (first agent, agents, real size) of each group
        starts = itertools.accumulate([n for n, _, _ in layout.groups.values()], initial=0)
        self._group_rows = [
            (s, g, d) for s, (g, d, _) in zip(starts, layout.groups.values(), strict=False)
        ]
        # rows of critic i's first layer that read agent i's own action
        own = torch.arange(n).unsqueeze(-1) * a + torch.arange(a) + self.n_obs
        self.register_buffer("own_rows", own, persistent=False)
        self.register_buffer("agents", torch.arange(n).unsqueeze(-1), persistent=False)
        self._cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
        self._sharing = False  # inside share_observation_part

    def reset_parameters(self) -> None:
        """Re-initialise every critic (``nn.Linear``'s default initialisation)."""
        self.first.reset_parameters()
        self.rest.reset_parameters()
        self._cache.clear()

    @contextlib.contextmanager
    def share_observation_part(self) -> Iterator[None]:
        """Within it, a call that trains no first-layer parameter reuses the observation
        product an earlier call made on the same observations (see :meth:`_observation_part`);
        on leaving it the products are dropped. ``JointDDPGLoss.share_first_layer`` opens it
        around one update's losses. Open it only around calls between which no parameter
        changes: a fused optimiser (``fused=True``) or a write through ``.data`` changes a
        parameter without bumping the version counter the reuse is keyed on.
        """
        outer = self._open_sharing()
        try:
            yield
        finally:
            self._close_sharing(outer)

    def _open_sharing(self) -> bool:
        """Start sharing; returns whether it was already on (for :meth:`_close_sharing`).
        Plain methods, not a context, so that ``JointDDPGLoss.share_first_layer`` can open
        it on every update for the price of two calls."""
        state = self.__dict__  # nn.Module's __setattr__ is slow; this is a plain flag
        outer, state["_sharing"] = state.get("_sharing", False), True
        return outer

    def _close_sharing(self, outer: bool) -> None:
        self.__dict__["_sharing"] = outer
        if not outer:
            self._cache.clear()

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        state["_cache"], state["_sharing"] = {}, False  # a batch's products: not state
        return state

    def _observation_part(
        self, flat_obs: torch.Tensor, w: torch.Tensor, b: torch.Tensor
    ) -> torch.Tensor:
        """``b + obs_real @ W_obs`` for every critic, ``[N, B, width]``, reused when possible.

        ``DDPGLoss`` evaluates the online critic on the sampled observations twice per update
        (in ``loss_value`` and, with detached weights, in ``loss_actor``): the same storage
        and the same parameter versions. Inside :meth:`share_observation_part` the second
        call reuses the first's product (detached: ``loss_actor`` never trains the critic),
        which saves the update's largest matrix product. A call that would train ``W_obs``
        (grad enabled and the weights requiring it) always computes its own. The key is the
        observations' storage and version counter and the first-layer parameters' storage
        and version counters; an entry holds a reference to its observations, so their
        memory cannot be reused by another batch while it lives.
        """
        if not self.__dict__.get("_sharing", False):
            return self._observation_product(flat_obs, w, b)
        w_param, b_param = self.first.weights[0], self.first.biases[0]
        key = (
            flat_obs.data_ptr(),
            flat_obs._version,  # in-place edits of the observations invalidate the entry
            flat_obs.shape,
            flat_obs.stride(),
            w_param.data_ptr(),
            w_param._version,
            b_param.data_ptr(),
            b_param._version,
        )
        hit = self._cache.get(key)
        trains = torch.is_grad_enabled() and (w.requires_grad or b.requires_grad)
        if hit is not None and not trains:  # a detached product cannot train W_obs
            return hit[1]
        out = self._observation_product(flat_obs, w, b)
        if len(self._cache) >= 2:  # the online and the target critic calls of one update
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = (flat_obs, out.detach())
        return out

    def _observation_product(
        self, flat_obs: torch.Tensor, w: torch.Tensor, b: torch.Tensor
    ) -> torch.Tensor:
        obs = flat_obs.reshape(-1, self.layout.n_agents, self.layout.obs_dim)
        rows = torch.cat(self.real_observations(obs), 1)
        return torch.baddbmm(b, rows.unsqueeze(0).expand(w.shape[0], -1, -1), w[:, : self.n_obs])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get((JOINT, "observation"))
        act = tensordict.get((JOINT, "action"))
        behaviour = tensordict.get((JOINT, "behaviour_action"), None)
        w, b = self.first.weights[0], self.first.biases[0]
        if self.first._shared:
            w, b = w[self.first.slots], b[self.first.slots]
        flat_obs = obs.reshape(-1, obs.shape[-2] * obs.shape[-1])
        n = self.layout.n_agents
        flat_act = act.reshape(-1, n * act.shape[-1])
        stored = flat_act if behaviour is None else behaviour.reshape(flat_act.shape)
        # first layer, [N, B, width]: observations, then the stored actions, of all agents
        h = self._observation_part(flat_obs, w, b)
        h = torch.bmm(stored.unsqueeze(0).expand(n, -1, -1), w[:, self.n_obs :]).add_(h)
        h = self.own_action_correction(h, flat_act, stored, self.first.weights[0])
        q = self.head(h, self.rest.weights, self.rest.biases, inplace=True)
        tensordict.set((JOINT, "state_action_value"), q.reshape(*obs.shape[:-2], n, 1))
        return tensordict

    # ------------------------------------------------ the same computation on raw tensors
    def first_layer(
        self,
        obs: torch.Tensor,
        stored: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
    ) -> torch.Tensor:
        """First-layer pre-activations ``[N, B, width]`` of every critic, stored actions.

        ``obs`` is ``[B, N, D]``, ``stored`` ``[B, N, A]``, ``weight``/``bias`` laid out as
        ``first.weights[0]``/``first.biases[0]``. Every critic reads the same inputs, so the
        layer is one matrix product ``[B, in + 1] @ [in + 1, N * width]`` over the real
        observations, the actions and a column of ones (the bias row), instead of
        :meth:`forward`'s batched products; the same values up to float rounding. The
        result is a ``[N, B, width]`` view of the product's ``[B, N * width]`` output.
        """
        if self.first._shared:
            weight, bias = weight[self.first.slots], bias[self.first.slots]
        n, width = weight.shape[0], weight.shape[-1]
        obs = obs.reshape(-1, *obs.shape[-2:])
        ones = obs.new_ones(obs.shape[0], 1)
        x = torch.cat([*self.real_observations(obs), stored.reshape(obs.shape[0], -1), ones], 1)
        # [in + 1, N, width] in one copy, then viewed as [in + 1, N * width]
        w = torch.cat([weight.transpose(0, 1), bias.transpose(0, 1)]).view(-1, n * width)
        return torch.mm(x, w).view(-1, n, width).transpose(0, 1)

    def real_observations(self, obs: torch.Tensor) -> list[torch.Tensor]:
        """The real (unpadded) entries of ``[B, N, D]`` observations as ``[B, k]`` blocks
        that concatenate to ``obs.reshape(B, -1)[:, obs_index]``: one block per full-width
        group, one per agent of a padded group. Every block is a view (no copy), so the
        first layer's ``cat`` is the only pass over them."""
        batch, full = obs.shape[0], obs.shape[-1]
        blocks = []
        for start, agents, size in self._group_rows:
            if size == full:
                blocks.append(obs.narrow(1, start, agents).reshape(batch, agents * size))
            else:
                blocks += [obs[:, start + k, :size] for k in range(agents)]
        return blocks

    def own_action_correction(
        self, h: torch.Tensor, act: torch.Tensor, stored: torch.Tensor, weight: torch.Tensor
    ) -> torch.Tensor:
        """``h`` with critic ``i``'s input of agent ``i``'s action moved from ``stored`` to ``act``.

        ``h`` is :meth:`first_layer`'s output; ``act`` and ``stored`` are ``[B, N * A]`` (or
        ``[B, N, A]``). Returns ``h`` itself when both are the same tensor, else a new tensor.
        """
        n, a = self.layout.n_agents, self.layout.action_dim
        act, stored = act.reshape(-1, n * a), stored.reshape(-1, n * a)
        if stored.data_ptr() == act.data_ptr():
            return h
        if self.first._shared:
            weight = weight[self.first.slots]
        own_delta = (act - stored).view(-1, n, a).transpose(0, 1)
        return h.baddbmm(own_delta, weight[self.agents, self.own_rows])

    def head(
        self,
        h: torch.Tensor,
        weights: Sequence[torch.Tensor],
        biases: Sequence[torch.Tensor],
        *,
        inplace: bool,
    ) -> torch.Tensor:
        """``[B, N, 1]`` values from first-layer pre-activations ``h`` ``[N, B, width]``.

        ``inplace`` applies the first ReLU in place (``h`` is then consumed).
        """
        h = torch.relu_(h) if inplace else torch.relu(h)
        return self.rest.functional(h, weights, biases).transpose(0, 1)
