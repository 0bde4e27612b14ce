"""The VMAS scenario of the dynamic ``simple_tag``: phased spawn regions, a bunker, and
MPE-faithful physics.

:class:`VmasDynamicTag` subclasses VMAS's own ``simple_tag`` scenario;
:class:`~ace_torchrl.envs.VmasTagEnv` (:mod:`ace_torchrl.envs.vmas_tag`) is TorchRL's
:class:`~torchrl.envs.VmasEnv` around it. Everything is vectorised over the batch of worlds,
from one world to thousands.

``mpe_faithful=True`` (on in the paper presets) removes what VMAS's port changed from the
MPE ``simple_tag`` the paper ran:

=====================  =============================  ====================================
aspect                 VMAS ``simple_tag``            ``mpe_faithful=True`` (= mpe2)
=====================  =============================  ====================================
arena                  walls at ``bound=1``           no walls
prey boundary penalty  none                           mpe2's ``bound(x)`` on each axis
integration            semi-implicit, 10 substeps     mpe2's order (move with the old
                                                      velocity, then damp, push, cap); 1 step
contact force          500, zero beyond contact       100, mpe2's softplus also just outside
                                                      contact
=====================  =============================  ====================================

Sizes (0.075 / 0.05 / 0.2), accelerations (3 / 4), speed caps (1.0 / 1.3), damping (0.25),
``dt`` (0.1), the collision rewards (+10 shared by the hunters, -10 per hit for a prey) and
the observation layout already agree. From the same start with the same forces the two stay
within float32 rounding of each other over an episode (``tests/test_fidelity.py``: positions
within 1e-4, rewards within 1e-3; measured ~3e-6 and ~1e-5). What still differs is listed in
the README ("VMAS vs mpe2").
"""

from __future__ import annotations

import torch
from vmas.scenarios.mpe.simple_tag import Scenario as _VmasSimpleTag
from vmas.simulator.core import Agent, Entity, World
from vmas.simulator.utils import TorchUtils

from ace_torchrl.envs._common import VMAS_TAG_FLAGS, PhaseController, check_bool
from ace_torchrl.envs.phases import GROUPS, Phase, check_phases

__all__ = ["MPEPhysicsWorld", "VmasDynamicTag", "mpe_boundary_penalty"]


def mpe_boundary_penalty(pos: torch.Tensor) -> torch.Tensor:
    """mpe2 ``simple_tag``'s prey penalty for leaving the screen, summed over the axes.

    Per axis, with ``x = |coordinate|``: 0 below 0.9, ``10 (x - 0.9)`` up to 1, then
    ``min(exp(2x - 2), 10)``. ``pos`` is ``[..., 2]``; the result is ``[...]``.
    """
    x = pos.abs()
    pen = torch.where(
        x < 0.9,
        torch.zeros_like(x),
        torch.where(x < 1.0, (x - 0.9) * 10, torch.clamp(torch.exp(2 * x - 2), max=10.0)),
    )
    return pen.sum(-1)


class MPEPhysicsWorld(World):
    """A VMAS :class:`~vmas.simulator.core.World` with mpe2's integrator and contact force.

    ``mpe_faithful=True`` (the default through ``make_tag_env``) runs the scenario in one:

    >>> from ace_torchrl.envs import VmasTagEnv
    >>> type(VmasTagEnv(num_envs=2, mpe_faithful=True, seed=0).scenario.world).__name__
    'MPEPhysicsWorld'

    * Integration (mpe2 ``World.integrate_state``): each entity moves with its *previous*
      velocity, then the velocity is damped, gets ``force / mass * dt`` and is capped. VMAS
      moves with the *new* velocity.
    * Contact (mpe2 ``World.get_collision_force``): ``contact_force * softplus(-(d - d_min)
      / k) * k`` along the centre line, also just *outside* contact, where the softplus tail
      still pushes (0.03 at 1 mm). VMAS cuts the force to zero beyond ``d_min``; here pairs
      within ``_CONTACT_REACH`` of touching get mpe2's force (further out it is below 1e-20).

    With one substep this reproduces mpe2's update up to float32 rounding.
    """

    _CONTACT_REACH = 0.05

    def _integrate_state(self, entity: Entity, substep: int) -> None:
        if not entity.movable:
            return
        dt = self._sub_dt
        drag = entity.drag if entity.drag is not None else self._drag
        entity.state.pos = entity.state.pos + entity.state.vel * dt
        vel = entity.state.vel * (1 - drag) + self.forces_dict[entity] / entity.mass * dt
        if entity.max_speed is not None:
            vel = TorchUtils.clamp_with_norm(vel, entity.max_speed)
        entity.state.vel = vel

    def collides(self, a: Entity, b: Entity) -> bool:
        if (not a.collides(b)) or (not b.collides(a)) or a is b:
            return False
        if not (a.movable or a.rotatable or b.movable or b.rotatable):
            return False
        if {a.shape.__class__, b.shape.__class__} not in self._collidable_pairs:
            return False
        reach = a.shape.circumscribed_radius() + b.shape.circumscribed_radius()
        dist = torch.linalg.vector_norm(a.state.pos - b.state.pos, dim=-1)
        return bool((dist <= reach + self._CONTACT_REACH).any())

    def _get_constraint_forces(
        self,
        pos_a: torch.Tensor,
        pos_b: torch.Tensor,
        dist_min,
        force_multiplier: float,
        attractive: bool = False,
    ):
        if attractive:  # joints; simple_tag has none
            return super()._get_constraint_forces(
                pos_a, pos_b, dist_min, force_multiplier, attractive
            )
        delta = pos_a - pos_b
        dist = torch.linalg.vector_norm(delta, dim=-1)
        k = self._contact_margin
        penetration = torch.nn.functional.softplus(-(dist - dist_min) / k) * k
        force = force_multiplier * delta / dist.clamp_min(1e-8).unsqueeze(-1)
        force = force * penetration.unsqueeze(-1)
        force = torch.where((dist < 1e-6).unsqueeze(-1), 0.0, force)
        return force, -force


#: ``make_world``'s boolean options (its own two and VMAS ``simple_tag``'s), and all of them.
_FLAGS = VMAS_TAG_FLAGS | {"mpe_faithful", "prey_boundary_penalty"}
_OPTIONS = _FLAGS | {
    "phases",
    "spawn_seed",
    "num_adversaries",
    "num_good_agents",
    "num_landmarks",
    "bound",
}


class VmasDynamicTag(_VmasSimpleTag):
    """VMAS ``simple_tag`` whose spawn regions and bunker follow a list of :class:`Phase`.

    Scenario options are keyword arguments of ``make_world`` (VMAS's convention), popped
    with their defaults, the rest handed to VMAS's ``simple_tag`` (``shape_agent_rew``,
    ``shape_adversary_rew``, ``agents_share_rew``, ``adversaries_share_rew``,
    ``observe_same_team``, ``observe_pos``, ``observe_vel``, ``respawn_at_catch``;
    ``bound`` only at its default 1.0, the frame of the phases' regions). An unknown option,
    or a flag that is not a bool, is refused.

    Keyword Args (to ``make_world``):
        phases (sequence of Phase): the phases; default one whole-map phase.
        num_adversaries (int): hunters, default 3.
        num_good_agents (int): prey, default 3.
        num_landmarks (int): obstacles, default 2.
        mpe_faithful (bool): mpe2's physics and rewards (see the module docstring);
            default False, VMAS's own.
        prey_boundary_penalty (bool): mpe2's prey penalty for leaving the arena; default
            ``mpe_faithful``.
        spawn_seed (int): seed of the scenario's own spawn generator (independent of the
            global torch RNG); default 0.

    A change of phase (:meth:`set_phase`) applies to each world at its next reset.

    Examples:
        >>> import vmas
        >>> from ace_torchrl.envs import Phase, Region
        >>> boxed = Phase(prey=Region((-1.0, -1.0), (-0.5, -0.5)))
        >>> env = vmas.make_env(VmasDynamicTag(), num_envs=4, phases=[boxed, Phase()],
        ...                     mpe_faithful=True, spawn_seed=0)
        >>> prey = [a for a in env.world.agents if not a.adversary]
        >>> bool((prey[0].state.pos <= -0.5).all())
        True
    """

    def make_world(self, batch_dim: int, device: torch.device, **kwargs) -> World:
        unknown = sorted(set(kwargs) - _OPTIONS)
        if unknown:  # VMAS's own check only warns
            raise ValueError(
                f"VmasDynamicTag: unknown option(s) {unknown}; allowed: {sorted(_OPTIONS)}"
            )
        for name in sorted(_FLAGS & set(kwargs)):
            check_bool(kwargs[name], name)
        if "bound" in kwargs and kwargs["bound"] != 1.0:  # walls would move, the spawns not
            raise ValueError(
                f"VmasDynamicTag: bound must be 1.0, got {kwargs['bound']!r}: agents spawn in "
                "their phase's regions, whose coordinates are fixed to [-1, 1]"
            )
        phases = kwargs.pop("phases", (Phase(),))
        self.mpe_faithful = bool(kwargs.pop("mpe_faithful", False))
        self.prey_boundary_penalty = bool(kwargs.pop("prey_boundary_penalty", self.mpe_faithful))
        spawn_seed = kwargs.pop("spawn_seed", 0)
        kwargs.setdefault("num_adversaries", 3)
        kwargs.setdefault("num_good_agents", 3)
        kwargs.setdefault("num_landmarks", 2)
        counts = (kwargs["num_adversaries"], kwargs["num_good_agents"], kwargs["num_landmarks"])
        self.phases = check_phases(
            phases, num_hunters=counts[0], num_prey=counts[1], num_obstacles=counts[2]
        )
        world = super().make_world(batch_dim, device, **kwargs)  # checks kwargs consumed
        if self.mpe_faithful:
            world = self._mpe_world(world)

        self._controller = PhaseController(self.phases, batch_dim, device)
        self._gen = torch.Generator(device=device)
        self._gen.manual_seed(int(spawn_seed if spawn_seed is not None else 0))
        self._build_tables(world, device)
        self._obs_cache: dict[bool, torch.Tensor] | None = None
        return world

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _mpe_world(stock: World) -> MPEPhysicsWorld:
        world = MPEPhysicsWorld(
            batch_dim=stock.batch_dim,
            device=stock.device,
            dt=0.1,
            substeps=1,
            drag=0.25,
            collision_force=100.0,
            contact_margin=1e-3,
            x_semidim=None,
            y_semidim=None,
        )
        # The entities were already sized, spawned and batched by VMAS's make_world: move them.
        world._agents = list(stock.agents)
        world._landmarks = list(stock.landmarks)
        return world

    def _build_tables(self, world: World, device: torch.device) -> None:
        lows = [[p.region(g).low for g in GROUPS] for p in self.phases]
        highs = [[p.region(g).high for g in GROUPS] for p in self.phases]
        self._spawn_low = torch.tensor(lows, dtype=torch.float32, device=device)  # [P, 3, 2]
        self._spawn_high = torch.tensor(highs, dtype=torch.float32, device=device)
        self._has_bunker = torch.tensor([p.bunker is not None for p in self.phases], device=device)
        no_box = ((0.0, 0.0), (0.0, 0.0))
        boxes = [(p.bunker.low, p.bunker.high) if p.bunker else no_box for p in self.phases]
        self._bunker_low = torch.tensor([b[0] for b in boxes], dtype=torch.float32, device=device)
        self._bunker_high = torch.tensor([b[1] for b in boxes], dtype=torch.float32, device=device)
        self._any_bunker = bool(self._has_bunker.any())

        agents = world.agents
        n = len(agents)
        good = [j for j, a in enumerate(agents) if not a.adversary]
        self._obs_plan = []
        self._team_rank: dict[str, int] = {}
        for team_is_adv in (True, False):
            idx = [i for i, a in enumerate(agents) if a.adversary == team_is_adv]
            if not idx:
                continue
            self._team_rank.update({agents[i].name: k for k, i in enumerate(idx)})
            others, vels = [], []
            for i in idx:
                same = [j for j in range(n) if j != i and agents[j].adversary == team_is_adv]
                o = [j for j in range(n) if j != i and (self.observe_same_team or j not in same)]
                v = [j for j in good if j != i and (team_is_adv or self.observe_same_team)]
                others.append(o)
                vels.append(v)
            self._obs_plan.append(
                (
                    team_is_adv,
                    torch.tensor(idx, device=device),
                    torch.tensor(others, dtype=torch.long, device=device).view(len(idx), -1),
                    torch.tensor(vels, dtype=torch.long, device=device).view(len(idx), -1),
                )
            )

    # ------------------------------------------------------------------------ phases
    @property
    def phase(self) -> int:
        """The phase the next reset starts (see :meth:`set_phase`)."""
        return self._controller.phase

    def set_phase(self, index: int) -> None:
        """Start phase ``index`` at each world's next reset; running episodes are untouched."""
        self._controller.set_phase(index)

    @property
    def active_phases(self) -> torch.Tensor:
        """``[B]`` the phase each world is playing now."""
        return self._controller.active

    def seed_spawns(self, seed: int) -> None:
        """Reseed the spawn generator."""
        self._gen.manual_seed(int(seed))

    def skip_reset_draws(self) -> None:
        """Draw what one reset of every world draws from the spawn generator, and drop it."""
        world = self.world
        for _ in range(len(world.agents) + len(world.landmarks)):
            torch.rand((world.batch_dim, world.dim_p), generator=self._gen, device=world.device)

    # ------------------------------------------------------------------------- reset
    def _as_mask(self, env_index: int | torch.Tensor | None) -> torch.Tensor | None:
        if env_index is None:
            return None
        if isinstance(env_index, torch.Tensor) and env_index.dtype == torch.bool:
            return env_index.view(-1).to(self.world.device)
        mask = torch.zeros(self.world.batch_dim, dtype=torch.bool, device=self.world.device)
        mask[env_index] = True
        return mask

    def reset_world_at(self, env_index: int | torch.Tensor | None = None) -> None:
        """Respawn every entity uniformly inside its region of the pending phase.

        ``env_index`` is ``None`` (every world), an int (one world, VMAS's convention) or a
        ``[B]`` bool mask (any subset at once; :class:`VmasTagEnv` uses it for partial resets).
        """
        mask = self._as_mask(env_index)
        p = self._controller.phase
        if mask is None:
            self._controller.active.fill_(p)
        else:
            self._controller.active.masked_fill_(mask, p)
        world = self.world
        plan = [(a, 0 if a.adversary else 1) for a in world.agents]
        plan += [(landmark, 2) for landmark in world.landmarks]
        for entity, group in plan:
            low, high = self._spawn_low[p, group], self._spawn_high[p, group]
            u = torch.rand((world.batch_dim, world.dim_p), generator=self._gen, device=world.device)
            pos = low + (high - low) * u
            if mask is not None:
                pos = torch.where(mask.unsqueeze(-1), pos, entity.state.pos)
            entity.set_pos(pos, batch_index=None)
        self._obs_cache = None

    # ---------------------------------------------------------------------- rewards
    def reward(self, agent: Agent) -> torch.Tensor:
        """VMAS ``simple_tag``'s reward; with ``respawn_at_catch`` the caught prey respawn as
        there (uniform in the arena, at rest), drawn from the spawn generator instead of
        torch's global one, so that the env's seed decides them."""
        respawn = self.respawn_at_catch
        self.respawn_at_catch = False  # VMAS's own respawn draws from the global generator
        try:
            rew = super().reward(agent)
        finally:
            self.respawn_at_catch = respawn
        if respawn and agent is self.world.agents[0]:
            world = self.world
            for prey in self.good_agents():
                for hunter in self.adversaries():
                    caught = self.is_collision(prey, hunter)
                    fresh = torch.empty(
                        (world.batch_dim, world.dim_p), device=world.device, dtype=torch.float32
                    ).uniform_(-self.bound, self.bound, generator=self._gen)
                    prey.state.pos[caught] = fresh[caught]
                    prey.state.vel[caught] = 0.0
        return rew

    def agent_reward(self, agent: Agent) -> torch.Tensor:
        rew = super().agent_reward(agent)
        if self.prey_boundary_penalty:
            rew = rew - mpe_boundary_penalty(agent.state.pos)
        return rew

    # ------------------------------------------------------------------ observations
    def hidden_agents(self, positions: torch.Tensor) -> torch.Tensor | None:
        """``[B, N]`` which agents (in ``world.agents`` order) are inside their world's bunker.

        ``positions`` is ``[B, N, 2]``. ``None`` when no phase has a bunker.
        """
        if not self._any_bunker:
            return None
        active = self._controller.active
        low = self._bunker_low[active].unsqueeze(1)
        high = self._bunker_high[active].unsqueeze(1)
        inside = ((positions >= low) & (positions <= high)).all(-1)
        return inside & self._has_bunker[active].unsqueeze(1)

    def observe_teams(self) -> dict[bool, torch.Tensor]:
        """Every agent's observation at once: ``{is_adversary: [B, n_team, obs_dim]}``.

        The layout is VMAS ``simple_tag``'s, with the bunker applied: relative positions and
        velocities of hidden agents read zero.
        """
        if self._obs_cache is not None:
            return self._obs_cache
        agents = self.world.agents
        pos = torch.stack([a.state.pos for a in agents], dim=1)  # [B, N, 2]
        vel = torch.stack([a.state.vel for a in agents], dim=1)
        landmarks = self.world.landmarks
        marks = torch.stack([m.state.pos for m in landmarks], dim=1) if landmarks else None
        hidden = self.hidden_agents(pos)
        out: dict[bool, torch.Tensor] = {}
        for team, idx, others, vels in self._obs_plan:
            own = pos[:, idx]  # [B, n, 2]
            parts = []
            if self.observe_vel:
                parts.append(vel[:, idx])
            if self.observe_pos:
                parts.append(own)
            if marks is not None:
                parts.append((marks.unsqueeze(1) - own.unsqueeze(2)).flatten(2))
            rel = pos[:, others] - own.unsqueeze(2)  # [B, n, k, 2]
            seen_vel = vel[:, vels]  # [B, n, q, 2]
            if hidden is not None:
                rel = rel.masked_fill(hidden[:, others].unsqueeze(-1), 0.0)
                seen_vel = seen_vel.masked_fill(hidden[:, vels].unsqueeze(-1), 0.0)
            parts += [rel.flatten(2), seen_vel.flatten(2)]
            out[team] = torch.cat(parts, dim=-1)
        self._obs_cache = out
        return out

    def observation(self, agent: Agent) -> torch.Tensor:
        """``simple_tag``'s observation (bunker applied), computed for all agents at once."""
        if agent is self.world.agents[0]:
            self._obs_cache = None
        return self.observe_teams()[agent.adversary][:, self._team_rank[agent.name]]

    def post_step(self) -> None:
        self._obs_cache = None
