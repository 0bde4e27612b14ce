"""Pieces shared by the VMAS and mpe2 backends: group names, phase bookkeeping, output layout.

Both backends hand TorchRL the same keys, so a loss or a policy written for one runs on the
other:

* ``("adversary", "observation")``, ``("agent", "observation")``: per-agent observations,
  shape ``[B, n_group, obs_dim]`` in ``simple_tag``'s layout
  ``[self_vel, self_pos, obstacle_rel_pos..., other_agent_rel_pos..., prey_vel...]``.
* ``(group, "action")`` and ``(group, "reward")`` (``[B, n_group, 1]``).
* ``"done"``, ``"terminated"``, ``"truncated"`` at the root (``[B, 1]``): the horizon is a
  truncation, as in mpe2 (``max_cycles``), never a termination.
* ``"phase"`` (``[B, 1]``, int64): the phase each world is playing, constant over an episode.
* ``(group, "done")`` and ``(group, "terminated")``: the root flags expanded to
  ``[B, n_group, 1]``, as TorchRL's multi-agent DDPG expects. They are in the done spec
  (``env.done_keys``), each equal to its root flag in every world, so TorchRL's resets
  read the same episode ends from either.
* ``(group, "episode_reward")``: the return so far in the current episode (TorchRL's
  ``RewardSum`` convention), and ``"step_count"`` (TorchRL's ``StepCounter`` convention).

The bookkeeping is built into the environments rather than stacked as TorchRL transforms:
at 512 VMAS worlds one step of the simulator costs ~3 ms and four transforms cost ~1.7 ms,
so fusing them is what keeps the wrapper within 10% of raw VMAS
(``benchmarks/bench_envs.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from ace_torchrl.envs.phases import Phase

__all__ = [
    "HUNTER_GROUP",
    "PREY_GROUP",
    "EpisodeBookkeeping",
    "PhaseController",
    "PhasedTagEnvMixin",
]

#: TorchRL group of the hunters (``simple_tag``'s adversaries).
HUNTER_GROUP = "adversary"
#: TorchRL group of the prey (``simple_tag``'s good agents).
PREY_GROUP = "agent"


def draw_seed() -> int:
    """A seed from torch's global generator, for ``seed=None`` (both backends draw it so)."""
    return int(torch.randint(0, 2**31 - 1, ()).item())


def check_int(value: object, name: str, *, minimum: int) -> int:
    """``value`` as an int >= ``minimum``, else a ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def check_bool(value: object, name: str) -> bool:
    """``value`` if it is a bool, else a ``ValueError`` naming ``name`` (a truthiness read
    would take ``"False"`` or ``"off"`` for True)."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be a bool (True or False), got {value!r}")
    return value


#: VMAS ``simple_tag``'s boolean options, which ``VmasDynamicTag`` hands through.
VMAS_TAG_FLAGS = frozenset(
    {
        "shape_agent_rew",
        "shape_adversary_rew",
        "agents_share_rew",
        "adversaries_share_rew",
        "observe_same_team",
        "observe_pos",
        "observe_vel",
        "respawn_at_catch",
    }
)


class PhaseController:
    """Which phase each sub-environment plays, and which one the next reset will start.

    ``set_phase(i)`` only changes the *pending* phase; a sub-environment adopts it at its next
    reset (mpe2's curriculum convention), so a running episode is never changed midway.
    """

    def __init__(
        self, phases: Sequence[Phase], num_envs: int, device: torch.device | str = "cpu"
    ) -> None:
        self.phases: tuple[Phase, ...] = tuple(phases)
        self._pending = 0
        #: ``[B]`` phase index each sub-environment is playing now.
        self.active = torch.zeros(num_envs, dtype=torch.long, device=device)

    @property
    def phase(self) -> int:
        return self._pending

    def set_phase(self, index: int) -> None:
        n = len(self.phases)
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < n:
            raise ValueError(f"phase index must be an int in [0, {n - 1}], got {index!r}")
        self._pending = index

    def state_dict(self) -> dict[str, object]:
        return {"pending": self._pending, "active": self.active.clone()}

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.set_phase(int(state["pending"]))  # type: ignore[arg-type]
        self.active.copy_(state["active"])  # type: ignore[arg-type]


class EpisodeBookkeeping:
    """Step counts, truncation, per-group returns and expanded done flags for a batch of worlds.

    Args:
        group_sizes: agents per TorchRL group, e.g. ``{"adversary": 3, "agent": 3}``.
        num_envs: the batch size ``B``.
        max_steps: the horizon; an episode is truncated after this many steps.
        device: where the outputs live.
    """

    def __init__(
        self,
        group_sizes: dict[str, int],
        num_envs: int,
        max_steps: int,
        device: torch.device,
        num_phases: int = 1,
    ) -> None:
        self.group_sizes = dict(group_sizes)
        self.num_phases = num_phases
        self.num_envs = num_envs
        self.max_steps = max_steps
        self.device = device
        self.steps = torch.zeros(num_envs, 1, dtype=torch.long, device=device)
        self.returns = {
            g: torch.zeros(num_envs, n, 1, device=device) for g, n in self.group_sizes.items()
        }
        self._false = torch.zeros(num_envs, 1, dtype=torch.bool, device=device)

    # ----------------------------------------------------------------------------- specs
    def done_spec(self) -> Composite:
        """The unbatched done spec: root ``done``/``terminated``/``truncated``, and each group's
        ``(group, "done")``/``(group, "terminated")`` (the root flags expanded to its agents).

        The group flags are done flags, so they live here and not in the observation spec:
        code that builds a policy from the observation spec (BenchMARL's models, a
        ``MultiAgentMLP`` over ``full_observation_spec[group]``) never takes them as inputs.
        """
        flag = Categorical(n=2, shape=torch.Size((1,)), dtype=torch.bool, device=self.device)
        spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())
        for g, n in self.group_sizes.items():
            group_flag = Categorical(
                n=2, shape=torch.Size((n, 1)), dtype=torch.bool, device=self.device
            )
            spec[g] = Composite(
                done=group_flag, terminated=group_flag.clone(), shape=torch.Size((n,))
            )
        return spec

    def add_observation_specs(self, observation_spec: Composite) -> None:
        """Add the bookkeeping entries to an unbatched observation spec, in place.

        ``step_count``, ``phase`` and each group's ``episode_reward`` (the return so far, as
        TorchRL's ``RewardSum`` would write it; an observation in TorchRL's convention, not
        a policy input: a policy should read ``(group, "observation")``).
        """
        observation_spec["step_count"] = Bounded(
            low=0,
            high=self.max_steps,
            shape=torch.Size((1,)),
            dtype=torch.int64,
            device=self.device,
        )
        observation_spec["phase"] = Bounded(
            low=0,
            high=max(self.num_phases - 1, 0),
            shape=torch.Size((1,)),
            dtype=torch.int64,
            device=self.device,
        )
        for g, n in self.group_sizes.items():
            observation_spec[g, "episode_reward"] = Unbounded(
                shape=torch.Size((n, 1)), device=self.device
            )

    # ---------------------------------------------------------------------------- outputs
    def reset(self, mask: torch.Tensor | None) -> None:
        """Restart the counters of the sub-environments in ``mask`` (all when ``None``)."""
        if mask is None:
            self.steps.zero_()
            for r in self.returns.values():
                r.zero_()
        else:
            self.steps.masked_fill_(mask.view(-1, 1), 0)
            for r in self.returns.values():
                r.masked_fill_(mask.view(-1, 1, 1), 0.0)

    def reset_output(
        self, observations: dict[str, torch.Tensor], phase: torch.Tensor
    ) -> TensorDict:
        """The tensordict ``_reset`` returns.

        Args:
            observations: per-group ``[B, n, d]``.
            phase: ``[B]`` the phase each world plays.
        """
        source: dict[str, object] = {
            "done": self._false.clone(),
            "terminated": self._false.clone(),
            "truncated": self._false.clone(),
            "step_count": self.steps.clone(),
            "phase": phase.reshape(-1, 1).clone(),
        }
        for g, obs in observations.items():
            n = self.group_sizes[g]
            flag = self._false.unsqueeze(-1).expand(self.num_envs, n, 1).clone()
            source[g] = TensorDict(
                {
                    "observation": obs,
                    "done": flag,
                    "terminated": flag.clone(),
                    "episode_reward": self.returns[g].clone(),
                },
                batch_size=(self.num_envs, n),
                device=self.device,
            )
        return TensorDict(source, batch_size=(self.num_envs,), device=self.device)

    def step_output(
        self,
        observations: dict[str, torch.Tensor],
        rewards: dict[str, torch.Tensor],
        terminated: torch.Tensor,
        phase: torch.Tensor,
    ) -> TensorDict:
        """The tensordict ``_step`` returns.

        Args:
            observations: per-group ``[B, n, d]``.
            rewards: per-group ``[B, n, 1]``.
            terminated: ``[B, 1]`` bool, the simulator's own termination.
            phase: ``[B]`` the phase each world plays.
        """
        self.steps += 1
        truncated = self.steps >= self.max_steps
        done = terminated | truncated
        source: dict[str, object] = {
            "done": done,
            "terminated": terminated,
            "truncated": truncated,
            "step_count": self.steps.clone(),
            "phase": phase.reshape(-1, 1).clone(),
        }
        for g, obs in observations.items():
            n = self.group_sizes[g]
            ret = self.returns[g]
            ret += rewards[g]
            source[g] = TensorDict(
                {
                    "observation": obs,
                    "reward": rewards[g],
                    "done": done.unsqueeze(-1).expand(self.num_envs, n, 1).clone(),
                    "terminated": terminated.unsqueeze(-1).expand(self.num_envs, n, 1).clone(),
                    "episode_reward": ret.clone(),
                },
                batch_size=(self.num_envs, n),
                device=self.device,
            )
        return TensorDict(source, batch_size=(self.num_envs,), device=self.device)


class PhasedTagEnvMixin:
    """The phase API of both backends' TorchRL envs.

    Needs ``self.scenario`` (``phases``, ``phase``, ``set_phase``), ``self._book`` (an
    :class:`EpisodeBookkeeping`) and two accessors: ``_entities()`` (one world's agents and
    landmarks) and ``_active_phase_tensor()`` (``[num_envs]``).
    """

    @property
    def phases(self) -> tuple[Phase, ...]:
        """The phases this environment walks through."""
        return self.scenario.phases

    @property
    def phase(self) -> int:
        """The phase the next reset starts."""
        return self.scenario.phase

    def set_phase(self, index: int) -> None:
        """Start phase ``index`` at each world's next reset; running episodes are untouched."""
        self.scenario.set_phase(index)

    @property
    def active_phases(self) -> torch.Tensor:
        """``[num_envs]`` the phase each world is playing now."""
        return self._active_phase_tensor().clone()

    def rng_state_before_reset(self) -> dict:
        """The random state :meth:`get_rng_state` returned just before the last full reset.

        Restoring it and resetting every world again draws that reset's initial states and
        leaves the env in the random state it reached after it. A checkpoint taken between two
        batches, where the collector's auto-reset has already drawn the next episodes, stores
        this state, so that a resume (which resets) replays that reset instead of drawing other
        episodes (``Run``'s SIGTERM checkpoints).
        """
        state = getattr(self, "_rng_before_reset", None)
        return self.get_rng_state() if state is None else state

    def _note_full_reset(self) -> None:
        """Backends call this first in a reset of every world, before anything is drawn."""
        self._rng_before_reset = self.get_rng_state()

    @property
    def max_steps(self) -> int:
        """Episode length: an episode is truncated after this many steps."""
        return self._book.max_steps

    @property
    def entity_counts(self) -> dict[str, int]:
        """``{"hunters": ..., "prey": ..., "obstacles": ...}``."""
        agents, landmarks = self._entities()
        n_adv = sum(bool(a.adversary) for a in agents)
        return {"hunters": n_adv, "prey": len(agents) - n_adv, "obstacles": len(landmarks)}
