"""Dynamic ``simple_tag`` on mpe2 (the simulator the paper ran), batched for TorchRL.

:class:`MPEDynamicTag` subclasses mpe2's own ``simple_tag`` scenario: spawn regions and a
bunker from a list of :class:`~ace_torchrl.envs.Phase`, mpe2's physics and rewards untouched.
With the default whole-map phase it draws exactly what mpe2 draws (same seed, same world).

:class:`MPETagEnv` is one TorchRL :class:`~torchrl.envs.EnvBase` over ``num_envs`` mpe2
worlds. TorchRL's ``PettingZooWrapper`` around mpe2's parallel env runs at ~0.44x mpe2's raw
speed here (dict-of-agents conversions on every step); this class skips the PettingZoo layer
and steps all its worlds at once as arrays (:mod:`ace_torchrl.envs._mpe_batched`: mpe2's
physics, rewards and observations operation for operation, bitwise mpe2's results), or with
``vectorized=False`` drives mpe2's ``World.step`` one world after the other
(``benchmarks/bench_envs.py`` measures both).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from gymnasium.utils import seeding
from mpe2._mpe_utils.core import World
from mpe2.simple_tag.simple_tag import Scenario as _MPESimpleTag
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from ace_torchrl.envs._common import (
    HUNTER_GROUP,
    PREY_GROUP,
    EpisodeBookkeeping,
    PhaseController,
    PhasedTagEnvMixin,
    check_bool,
    check_int,
    draw_seed,
)
from ace_torchrl.envs._mpe_batched import BatchedTag, supported
from ace_torchrl.envs.phases import Phase, check_phases

__all__ = ["MPEDynamicTag", "MPETagEnv", "world_seeds"]

_MOVE_DIM = 5  # mpe2's continuous action: [no_action, left, right, down, up] in [0, 1]


class MPEDynamicTag(_MPESimpleTag):
    """mpe2 ``simple_tag`` whose spawn regions and bunker follow a list of :class:`Phase`.

    Works inside mpe2's own ``SimpleEnv`` too: :meth:`set_phase` takes effect at the next
    ``reset_world`` (mpe2's curriculum convention). Each world remembers the phase it was
    reset in (``world.phase_index``), which decides its bunker.

    Args:
        phases: the phases; default one whole-map phase (mpe2's own spawns).

    Keyword Args:
        shape_agent_rew: mpe2's optional prey shaping (+0.1 x distance to each hunter).
        shape_adversary_rew: mpe2's optional hunter shaping (-0.1 x the sum over hunters of
            the distance to the nearest prey).

    Examples:
        >>> import numpy as np
        >>> from ace_torchrl.envs import Phase, Region
        >>> sc = MPEDynamicTag([Phase(prey=Region((-1.0, -1.0), (-0.5, -0.5)))])
        >>> world = sc.make_world(num_good=3, num_adversaries=3, num_obstacles=2)
        >>> sc.reset_world(world, np.random.default_rng(0))
        >>> all(a.state.p_pos.max() <= -0.5 for a in sc.good_agents(world))
        True
    """

    def __init__(
        self,
        phases: Sequence[Phase] | Phase | None = None,
        *,
        shape_agent_rew: bool = False,
        shape_adversary_rew: bool = False,
    ) -> None:
        super().__init__()
        if phases is None:
            phases = (Phase(),)
        self.phases = tuple(phases) if not isinstance(phases, Phase) else (phases,)
        self.shape_agent_rew = check_bool(shape_agent_rew, "shape_agent_rew")
        self.shape_adversary_rew = check_bool(shape_adversary_rew, "shape_adversary_rew")
        self._controller = PhaseController(self.phases, 0)

    # ------------------------------------------------------------------------ phases
    @property
    def phase(self) -> int:
        """The phase the next ``reset_world`` starts."""
        return self._controller.phase

    def set_phase(self, index: int) -> None:
        """Start phase ``index`` at the next ``reset_world`` of each world."""
        self._controller.set_phase(index)

    # ------------------------------------------------------------------ world set-up
    def make_world(
        self, num_good: int = 1, num_adversaries: int = 3, num_obstacles: int = 2
    ) -> World:
        self.phases = check_phases(
            self.phases,
            num_hunters=num_adversaries,
            num_prey=num_good,
            num_obstacles=num_obstacles,
        )
        world = super().make_world(num_good, num_adversaries, num_obstacles)
        world.phase_index = 0
        return world

    def reset_world(self, world: World, np_random: np.random.Generator) -> None:
        """mpe2's ``reset_world``, each group drawn uniformly from its phase region.

        The draws are made in mpe2's order with mpe2's calls, so the whole-map phase
        reproduces mpe2's own initial states for the same generator.
        """
        phase = self.phases[self.phase]
        world.phase_index = self.phase
        for agent in world.agents:
            agent.color = (
                np.array([0.85, 0.35, 0.35]) if agent.adversary else np.array([0.35, 0.85, 0.35])
            )
        for landmark in world.landmarks:
            landmark.color = np.array([0.25, 0.25, 0.25])
        for agent in world.agents:
            region = phase.hunters if agent.adversary else phase.prey
            agent.state.p_pos = _uniform(np_random, region.low, region.high, world.dim_p)
            agent.state.p_vel = np.zeros(world.dim_p)
            agent.state.c = np.zeros(world.dim_c)
        for landmark in world.landmarks:
            if not landmark.boundary:
                region = phase.obstacles
                landmark.state.p_pos = _uniform(np_random, region.low, region.high, world.dim_p)
                landmark.state.p_vel = np.zeros(world.dim_p)

    # ---------------------------------------------------------------------- rewards
    def agent_reward(self, agent, world: World) -> float:
        rew = super().agent_reward(agent, world)
        if self.shape_agent_rew:
            for adv in self.adversaries(world):
                rew += 0.1 * np.sqrt(np.sum(np.square(agent.state.p_pos - adv.state.p_pos)))
        return rew

    def adversary_reward(self, agent, world: World) -> float:
        rew = super().adversary_reward(agent, world)
        if self.shape_adversary_rew:
            prey = self.good_agents(world)
            for adv in self.adversaries(world):
                rew -= 0.1 * min(
                    np.sqrt(np.sum(np.square(a.state.p_pos - adv.state.p_pos))) for a in prey
                )
        return rew

    # ------------------------------------------------------------------ observations
    def hidden_agents(self, world: World) -> list[bool]:
        """Which agents (``world.agents`` order) are inside this world's bunker now."""
        bunker = self.phases[world.phase_index].bunker
        if bunker is None:
            return [False] * len(world.agents)
        return [bunker.contains(*a.state.p_pos) for a in world.agents]

    def observation(self, agent, world: World) -> np.ndarray:
        """mpe2's observation; relative position and velocity of bunkered agents read 0."""
        obs = super().observation(agent, world)
        if self.phases[world.phase_index].bunker is None:
            return obs
        hidden = self.hidden_agents(world)
        n_marks = sum(not m.boundary for m in world.landmarks)
        pos_at = 4 + 2 * n_marks
        vel_at = pos_at + 2 * (len(world.agents) - 1)
        k_pos = k_vel = 0
        for other, is_hidden in zip(world.agents, hidden, strict=True):
            if other is agent:
                continue
            if is_hidden:
                obs[pos_at + 2 * k_pos : pos_at + 2 * k_pos + 2] = 0.0
                if not other.adversary:
                    obs[vel_at + 2 * k_vel : vel_at + 2 * k_vel + 2] = 0.0
            k_pos += 1
            k_vel += not other.adversary
        return obs


def _uniform(rng: np.random.Generator, low, high, dim: int) -> np.ndarray:
    # A scalar box keeps mpe2's exact call (`uniform(-1, +1, dim_p)`), hence its exact draws.
    if low[0] == low[1] and high[0] == high[1]:
        return rng.uniform(low[0], high[0], dim)
    return rng.uniform(np.asarray(low), np.asarray(high))


def world_seeds(seed: int | None, num_envs: int) -> list[int]:
    """The seeds of ``num_envs`` worlds of a run seeded ``seed``: world 0 ``seed`` itself
    (mpe2's own world for that seed), world ``i`` numpy's ``SeedSequence([seed, i])``. With
    ``seed + i`` instead, run ``seed=1`` replayed run ``seed=0``'s worlds 1 to N - 1.

    Examples:
        >>> world_seeds(0, 3)[0], len(set(world_seeds(0, 4) + world_seeds(1, 4)))
        (0, 8)
    """
    base = 0 if seed is None else int(seed)
    return [base] + [
        int(np.random.SeedSequence([base, i]).generate_state(1)[0]) for i in range(1, num_envs)
    ]


class MPETagEnv(PhasedTagEnvMixin, EnvBase):
    """A batch of mpe2 dynamic ``simple_tag`` worlds as one TorchRL environment.

    Groups ``"adversary"`` (hunters) and ``"agent"`` (prey), keys as
    :class:`~ace_torchrl.envs.VmasTagEnv` (see :mod:`ace_torchrl.envs._common`). Actions are
    mpe2's continuous ones, ``[B, n, 5]`` in ``[0, 1]`` (clipped, as mpe2's
    ``ClipOutOfBoundsWrapper`` does); the force is ``(a[2] - a[1], a[4] - a[3]) * accel``.
    World 0 is seeded with ``seed``, so it plays exactly what ``mpe2.simple_tag_v3`` plays
    with the same seed; every other world with a seed of its own (:func:`world_seeds`), so
    that no two runs' seeds share a world's stream.

    Args:
        phases: the phases (at least one).

    Keyword Args:
        num_envs: worlds in the batch (>= 1).
        num_hunters, num_prey, num_obstacles: entity counts (3, 3, 2).
        max_steps: episode length, mpe2's ``max_cycles`` (25); a truncation.
        shape_agent_rew, shape_adversary_rew: mpe2's optional reward shaping.
        seed: base seed (default: drawn from torch's global generator).
        device: where the output tensors live.
        vectorized: step every world at once as arrays, with mpe2's operations in mpe2's
            order (the same results, bit for bit; 64x faster at 500 worlds, bench_envs.py); ``False``
            steps mpe2's ``World`` objects one by one. Either way ``worlds`` holds the
            current state in mpe2's objects.

    Examples:
        >>> from ace_torchrl.envs import Phase
        >>> env = MPETagEnv([Phase()], num_envs=4, seed=0)
        >>> td = env.rollout(25)
        >>> td["next", "adversary", "reward"].shape
        torch.Size([4, 25, 3, 1])
        >>> bool(td["next", "truncated"][:, -1].all())
        True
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
        shape_agent_rew: bool = False,
        shape_adversary_rew: bool = False,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        vectorized: bool = True,
    ) -> None:
        check_int(num_envs, "num_envs", minimum=1)
        check_int(max_steps, "max_steps", minimum=1)
        if seed is not None:
            check_int(seed, "seed", minimum=0)
        check_int(num_hunters, "num_hunters", minimum=1)
        check_int(num_prey, "num_prey", minimum=1)
        check_int(num_obstacles, "num_obstacles", minimum=0)
        if not isinstance(vectorized, bool):
            raise ValueError(f"vectorized must be True or False, got {vectorized!r}")
        phases = check_phases(
            (Phase(),) if phases is None else phases,
            num_hunters=num_hunters,
            num_prey=num_prey,
            num_obstacles=num_obstacles,
        )
        super().__init__(batch_size=torch.Size((num_envs,)), device=device)
        self.scenario = MPEDynamicTag(
            phases, shape_agent_rew=shape_agent_rew, shape_adversary_rew=shape_adversary_rew
        )
        self.worlds = [
            self.scenario.make_world(num_prey, num_hunters, num_obstacles) for _ in range(num_envs)
        ]
        self.num_envs = num_envs
        agents = self.worlds[0].agents
        self._n_hunters = num_hunters
        self._accel = np.array([a.accel for a in agents], dtype=np.float64)
        self._book = EpisodeBookkeeping(
            {HUNTER_GROUP: num_hunters, PREY_GROUP: num_prey},
            num_envs,
            max_steps,
            self.device,
            num_phases=len(phases),
        )
        self._active = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        if seed is None:  # drawn once: the first reset below replays the same seed
            seed = draw_seed()
        self._set_seed(seed)
        for world, rng in zip(self.worlds, self._rngs, strict=True):
            self.scenario.reset_world(world, rng)
        self._make_specs()
        self._set_seed(seed)  # the first reset draws what mpe2's reset(seed=seed) draws
        self._batch: BatchedTag | None = None
        if vectorized and supported(self.scenario, self.worlds):
            self._batch = BatchedTag(self.scenario, self.worlds)
            self._batch.load()  # the entities' states become views of its arrays

    @property
    def vectorized(self) -> bool:
        """Whether the worlds are stepped as arrays (see ``vectorized``)."""
        return self._batch is not None

    # ----------------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        world = self.worlds[0]
        dims = {
            g: len(
                self.scenario.observation(
                    next(a for a in world.agents if a.adversary == adv), world
                )
            )
            for g, adv in ((HUNTER_GROUP, True), (PREY_GROUP, False))
        }
        sizes = self._book.group_sizes
        obs = Composite(
            {
                g: Composite(
                    observation=Unbounded((sizes[g], dims[g]), device=self.device),
                    shape=(sizes[g],),
                )
                for g in sizes
            }
        )
        self._book.add_observation_specs(obs)
        self.full_observation_spec_unbatched = obs
        self.full_action_spec_unbatched = Composite(
            {
                g: Composite(
                    action=Bounded(0.0, 1.0, (sizes[g], _MOVE_DIM), device=self.device),
                    shape=(sizes[g],),
                )
                for g in sizes
            }
        )
        self.full_reward_spec_unbatched = Composite(
            {
                g: Composite(reward=Unbounded((sizes[g], 1), device=self.device), shape=(sizes[g],))
                for g in sizes
            }
        )
        self.full_done_spec_unbatched = self._book.done_spec()
        self._obs_dims = dims

    # ---------------------------------------------------------------------- phases
    def _entities(self) -> tuple[list, list]:
        return self.worlds[0].agents, self.worlds[0].landmarks

    def _active_phase_tensor(self) -> torch.Tensor:
        return self._active

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:  # set_seed(None): a fresh seed from torch's generator, as VMAS draws
            seed = draw_seed()
        self._rngs = [seeding.np_random(s)[0] for s in world_seeds(seed, self.num_envs)]

    def get_rng_state(self) -> dict:
        """Every world's generator state (for exact resumes)."""
        return {"worlds": [rng.bit_generator.state for rng in self._rngs]}

    def set_rng_state(self, state: dict) -> None:
        for rng, s in zip(self._rngs, state["worlds"], strict=True):
            rng.bit_generator.state = s

    # ------------------------------------------------------------------- reset/step
    def _observe(self) -> dict[str, torch.Tensor]:
        if self._batch is not None:
            phases = self.scenario.phases
            hunters, prey = self._batch.observations(
                [phases[world.phase_index].bunker for world in self.worlds]
            )
            out = {HUNTER_GROUP: hunters, PREY_GROUP: prey}
            return {
                g: torch.from_numpy(v.astype(np.float32)).to(self.device) for g, v in out.items()
            }
        n_h = self._n_hunters
        out = {
            g: np.empty((self.num_envs, self._book.group_sizes[g], d), dtype=np.float32)
            for g, d in self._obs_dims.items()
        }
        adv, prey = out[HUNTER_GROUP], out[PREY_GROUP]
        observe = self.scenario.observation
        for w, world in enumerate(self.worlds):
            for i, agent in enumerate(world.agents):
                if i < n_h:
                    adv[w, i] = observe(agent, world)
                else:
                    prey[w, i - n_h] = observe(agent, world)
        return {g: torch.from_numpy(v).to(self.device) for g, v in out.items()}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1).cpu()
            if mask.all():
                mask = None
        if mask is None:
            self._note_full_reset()
        reset = []
        for w, (world, rng) in enumerate(zip(self.worlds, self._rngs, strict=True)):
            if mask is None or mask[w]:
                self.scenario.reset_world(world, rng)  # sets every entity's whole state
                self._active[w] = world.phase_index
                reset.append(w)
        if self._batch is not None:
            self._batch.load(reset)
        self._book.reset(None if mask is None else mask.to(self.device))
        return self._book.reset_output(self._observe(), self._active)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = torch.cat(
            [tensordict.get((HUNTER_GROUP, "action")), tensordict.get((PREY_GROUP, "action"))],
            dim=1,
        )
        a = actions.detach().to("cpu", torch.float32).numpy().clip(0.0, 1.0)
        # mpe2 SimpleEnv._set_action: u = (a2 - a1, a4 - a3) in float32, scaled by accel.
        u = np.stack([a[..., 2] - a[..., 1], a[..., 4] - a[..., 3]], axis=-1).astype(np.float64)
        u *= self._accel[None, :, None]
        if self._batch is not None:
            self._batch.step(u)
            rewards = self._batch.rewards().astype(np.float32)
        else:
            rewards = self._world_by_world_step(u)
        rew = torch.from_numpy(rewards).to(self.device).unsqueeze(-1)
        per_group = {HUNTER_GROUP: rew[:, : self._n_hunters], PREY_GROUP: rew[:, self._n_hunters :]}
        terminated = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        return self._book.step_output(self._observe(), per_group, terminated, self._active)

    def _world_by_world_step(self, u: np.ndarray) -> np.ndarray:
        """mpe2's own ``World.step`` and rewards, one world after the other."""
        rewards = np.empty((self.num_envs, len(self._accel)), dtype=np.float32)
        reward = self.scenario.reward
        for w, world in enumerate(self.worlds):
            for i, agent in enumerate(world.agents):
                agent.action.u = u[w, i]
            world.step()
            for i, agent in enumerate(world.agents):
                rewards[w, i] = reward(agent, world)
        return rewards
