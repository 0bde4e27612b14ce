"""Dynamic ``simple_tag`` on VMAS as a TorchRL environment: :class:`VmasTagEnv` is TorchRL's
:class:`~torchrl.envs.VmasEnv` around :class:`~ace_torchrl.envs.vmas_scenario.VmasDynamicTag`
(the scenario, its phased spawns, its bunker and its MPE-faithful physics, documented in
:mod:`ace_torchrl.envs.vmas_scenario`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import VmasEnv

from ace_torchrl.envs._common import (
    HUNTER_GROUP,
    PREY_GROUP,
    EpisodeBookkeeping,
    PhasedTagEnvMixin,
    check_bool,
    check_int,
    draw_seed,
)
from ace_torchrl.envs.phases import Phase, check_phases
from ace_torchrl.envs.vmas_scenario import MPEPhysicsWorld, VmasDynamicTag, mpe_boundary_penalty

__all__ = ["MPEPhysicsWorld", "VmasDynamicTag", "VmasTagEnv", "mpe_boundary_penalty"]


class VmasTagEnv(PhasedTagEnvMixin, VmasEnv):
    """TorchRL's :class:`~torchrl.envs.VmasEnv` over :class:`VmasDynamicTag`.

    Groups ``"adversary"`` (hunters) and ``"agent"`` (prey); keys as described in
    :mod:`ace_torchrl.envs._common` (per-group returns, expanded done flags, truncation at
    ``max_steps``). Partial resets are vectorised. :meth:`set_phase` changes the phase at
    each world's next reset.

    Args:
        phases: the phases (at least one).

    Keyword Args:
        num_envs: parallel worlds (>= 1).
        num_hunters, num_prey, num_obstacles: entity counts (3, 3, 2).
        max_steps: episode length (25).
        mpe_faithful: mpe2's physics and rewards (see :mod:`ace_torchrl.envs.vmas_scenario`).
        continuous_actions: 2-D force actions in ``[-1, 1]`` (True) or VMAS's discrete ones.
        seed: seeds VMAS and the spawn generator (``None``: a spawn seed drawn from torch's
            global generator). ``env.set_seed(s)`` then a reset plays what an env built
            with ``seed=s`` plays first.
        device: ``"cpu"`` or ``"cuda"``.
        **scenario_kwargs: the rest of :class:`VmasDynamicTag`'s options.

    Examples:
        >>> from ace_torchrl.envs import Phase, Region, VmasTagEnv
        >>> env = VmasTagEnv([Phase(prey=Region((-1.0, -1.0), (-0.5, -0.5))), Phase()],
        ...                  num_envs=8, mpe_faithful=True, seed=0)
        >>> td = env.reset()
        >>> td["agent", "observation"].shape
        torch.Size([8, 3, 22])
        >>> env.set_phase(1)
        >>> int(env.active_phases.max())  # not before the next reset
        0
        >>> td = env.rollout(25)
        >>> td["next", "agent", "episode_reward"].shape
        torch.Size([8, 25, 3, 1])
    """

    def __init__(
        self,
        phases: Sequence[Phase] | Phase | None = None,
        *,
        num_envs: int = 1,
        num_hunters: int = 3,
        num_prey: int = 3,
        num_obstacles: int = 2,
        max_steps: int = 25,
        mpe_faithful: bool = False,
        continuous_actions: bool = True,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        **scenario_kwargs,
    ) -> None:
        check_int(num_envs, "num_envs", minimum=1)
        check_int(max_steps, "max_steps", minimum=1)
        check_bool(continuous_actions, "continuous_actions")
        check_bool(mpe_faithful, "mpe_faithful")
        if seed is not None:
            check_int(seed, "seed", minimum=0)
            if seed >= 2**32:  # VMAS seeds numpy's legacy generator with it
                raise ValueError(f"seed must be below 2**32 on the vmas backend, got {seed!r}")
        for name, value in (
            ("num_hunters", num_hunters),
            ("num_prey", num_prey),
            ("num_obstacles", num_obstacles),
        ):
            check_int(value, name, minimum=0 if name == "num_obstacles" else 1)
        phases = check_phases(
            (Phase(),) if phases is None else phases,
            num_hunters=num_hunters,
            num_prey=num_prey,
            num_obstacles=num_obstacles,
        )
        self._horizon = max_steps
        spawn_seed = draw_seed() if seed is None else seed  # seed=None: torch's generator
        super().__init__(
            VmasDynamicTag(),
            num_envs=num_envs,
            continuous_actions=continuous_actions,
            max_steps=None,  # the horizon is a truncation, handled here
            seed=seed,
            device=device,
            clamp_actions=True,
            phases=phases,
            mpe_faithful=mpe_faithful,
            spawn_seed=spawn_seed,
            num_adversaries=num_hunters,
            num_good_agents=num_prey,
            num_landmarks=num_obstacles,
            **scenario_kwargs,
        )

    # ---------------------------------------------------------------- specs and phases
    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        # ``self.scenario`` goes through EnvBase.__getattr__, which lists the env's dir() on
        # every access (~1 ms): the step reads the scenario directly.
        self._scenario = env.scenario
        if list(self.group_map) != [HUNTER_GROUP, PREY_GROUP]:
            raise ValueError(
                f"group_map must be the default {{{HUNTER_GROUP!r}: hunters, {PREY_GROUP!r}: "
                f"prey}}, got groups {list(self.group_map)}"
            )
        # The lean step needs continuous, noise-free, silent agents; otherwise VMAS's own.
        self._fast_step = (
            env.continuous_actions
            and env.world.dim_c == 0
            and all(not a.u_noise and a.action_script is None for a in env.agents)
        )
        self._book = EpisodeBookkeeping(
            {g: len(names) for g, names in self.group_map.items()},
            env.num_envs,
            self._horizon,
            self.device,
            num_phases=len(self.scenario.phases),
        )
        self.full_done_spec_unbatched = self._book.done_spec()
        obs_spec = self.full_observation_spec_unbatched
        self._book.add_observation_specs(obs_spec)
        self.full_observation_spec_unbatched = obs_spec

    def _entities(self) -> tuple[list, list]:
        return self._env.world.agents, self._env.world.landmarks

    def _active_phase_tensor(self) -> torch.Tensor:
        return self._scenario.active_phases

    def _set_seed(self, seed: int | None) -> None:
        super()._set_seed(seed)
        self._scenario.seed_spawns(draw_seed() if seed is None else seed)
        # VMAS's constructor resets every world once, drawing from the seeded generator
        # before TorchRL's first reset: the same draws, so that set_seed(s) then reset()
        # plays what an env built with seed=s plays first
        self._scenario.skip_reset_draws()

    def get_rng_state(self) -> dict:
        """Every random state a reset draws from (for exact resumes)."""
        from vmas.simulator.environment.environment import Environment

        return {
            "spawn": self.scenario._gen.get_state(),
            "vmas": [
                s.clone() if hasattr(s, "clone") else s for s in Environment.vmas_random_state
            ],
        }

    def set_rng_state(self, state: dict) -> None:
        from vmas.simulator.environment.environment import Environment

        self.scenario._gen.set_state(state["spawn"])
        Environment.vmas_random_state[:] = list(state["vmas"])

    # ------------------------------------------------------------------- reset/step
    def _observations(self) -> dict[str, torch.Tensor]:
        teams = self._scenario.observe_teams()
        return {HUNTER_GROUP: teams[True], PREY_GROUP: teams[False]}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1)
            if mask.all():
                mask = None
        if mask is None:
            self._note_full_reset()
            self._env.reset(return_observations=False)
        elif mask.any():
            self._scenario.env_reset_world_at(mask)  # one vectorised call, not a loop
        self._book.reset(mask)
        return self._book.reset_output(self._observations(), self._scenario.active_phases)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = [
            a for g in (HUNTER_GROUP, PREY_GROUP) for a in tensordict.get((g, "action")).unbind(1)
        ]
        if self._fast_step:
            rewards, terminated = self._simulate(actions)
        else:
            _, rews, dones, _ = self._env.step(actions)
            rewards = torch.stack(rews, dim=1)
            terminated = dones.reshape(-1, 1).to(torch.bool)
        n_hunters = self._book.group_sizes[HUNTER_GROUP]
        per_group = {
            HUNTER_GROUP: rewards[:, :n_hunters].unsqueeze(-1),
            PREY_GROUP: rewards[:, n_hunters:].unsqueeze(-1),
        }
        return self._book.step_output(
            self._observations(), per_group, terminated, self._scenario.active_phases
        )

    def _simulate(self, actions: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of the VMAS world, as ``vmas.Environment.step`` does it for this scenario.

        VMAS's generic ``step`` also validates and clones every action, swaps the global RNG
        state in and out, and clones every output; for continuous, noise-free, silent agents
        (``simple_tag``) the world ends in exactly the same state without that (the tests
        compare both step for step). Returns rewards ``[B, N]`` and terminated ``[B, 1]``.
        """
        env, world, scenario = self._env, self._env.world, self._scenario
        for agent, action in zip(env.agents, actions, strict=True):
            r = agent.action.u_range_tensor
            agent.action.u = (
                action.to(torch.float32).clamp(-r, r) * agent.action.u_multiplier_tensor
            )
        for agent in world.agents:
            scenario.env_process_action(agent)
        scenario.pre_step()
        world.step()
        scenario.post_step()
        env.steps += 1
        rewards = torch.stack([scenario.reward(agent) for agent in env.agents], dim=1)
        # VMAS's done() is one element expanded over the worlds (stride 0): a collector's
        # in-place reset of a batch that ends mid-episode cannot write into it
        terminated = scenario.done().reshape(-1, 1).to(torch.bool).clone()
        return rewards, terminated
