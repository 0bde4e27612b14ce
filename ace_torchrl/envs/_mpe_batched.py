"""mpe2's ``simple_tag`` step, rewards and observations for a batch of worlds, as array
operations: the same IEEE operations in the same order as mpe2's per-world Python, so the
results are bitwise mpe2's (``tests/test_mpe_tag.py`` checks them against mpe2's own
``World.step`` and scenario functions, and world 0 against ``simple_tag_v3``).

:class:`~ace_torchrl.envs.MPETagEnv` stepped its worlds one after the other through mpe2's
objects: ~2.7 ms a world-step at 500 worlds with the shaped reward, where collision forces
between every pair of entities alone made 28 small NumPy calls per world. Here each
quantity is one operation over ``[worlds, entities, entities]``.

What is reproduced, and why it is exact:

* ``World.apply_environment_force``: the force on entity ``i`` from ``j`` is
  ``contact_force * (p_i - p_j) / dist * penetration`` (for ``i > j`` mpe2 negates the
  pair's force; IEEE negation commutes with every operation here). Forces are added to the
  action force in mpe2's order, ``j = 0, 1, ...``, one ``j`` at a time.
* ``np.sum(np.square(d))`` over two elements is ``d0 * d0 + d1 * d1`` (NumPy's reduction
  adds the two squares).
* ``integrate_state``, the speed clamp, the capture and boundary rewards, the optional
  shaping of both teams, the observations and the bunker's hiding, each written as mpe2
  and :class:`~ace_torchrl.envs.MPEDynamicTag` write them; the boundary penalty's
  ``np.exp`` is called on the same scalars mpe2 calls it on.

Only the configuration ``simple_tag`` builds is supported (silent agents without action or
communication noise, no scripted agents, no boundary landmarks, full observability, unit
masses); :func:`supported` says whether a batch of worlds is one, and the env falls back to
mpe2's own objects otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["BatchedTag", "supported"]


def supported(scenario, worlds: Sequence) -> bool:
    """Whether :class:`BatchedTag` reproduces these worlds exactly (else use mpe2's objects)."""
    world = worlds[0]
    agents = world.agents
    if getattr(scenario, "num_landmark_neighbors", None) is not None:
        return False
    if getattr(scenario, "num_agent_neighbors", None) is not None:
        return False
    if any(lm.boundary or lm.movable or not lm.collide for lm in world.landmarks):
        return False
    for a in agents:
        if a.u_noise or a.c_noise or not a.silent or a.action_callback is not None:
            return False
        if not (a.movable and a.collide) or a.mass != 1.0:
            return False
    n_adv = sum(a.adversary for a in agents)
    return all(a.adversary for a in agents[:n_adv]) and all(world.dim_p == 2 for world in worlds)


class BatchedTag:
    """The state of ``len(worlds)`` mpe2 ``simple_tag`` worlds as arrays, stepped together.

    ``pos`` and ``vel`` are ``[worlds, entities, 2]`` float64 (agents, then landmarks, in
    mpe2's ``world.entities`` order), updated in place; after :meth:`load` every entity's
    ``state.p_pos`` and ``state.p_vel`` are views of them.
    """

    def __init__(self, scenario, worlds: Sequence) -> None:
        world = worlds[0]
        agents, landmarks = world.agents, world.landmarks
        self.scenario = scenario
        self.worlds = list(worlds)
        self.n_agents = len(agents)
        self.n_adv = sum(a.adversary for a in agents)
        self.n_entities = len(agents) + len(landmarks)
        self.size = np.array([e.size for e in agents + landmarks], dtype=np.float64)
        self.max_speed = np.array(
            [np.inf if a.max_speed is None else a.max_speed for a in agents], dtype=np.float64
        )
        self.dt, self.damping = world.dt, world.damping
        self.contact_force, self.contact_margin = world.contact_force, world.contact_margin
        n = len(worlds)
        self.pos = np.zeros((n, self.n_entities, 2))
        self.vel = np.zeros((n, self.n_entities, 2))
        # the pairs that push agent i: every other entity, in mpe2's order j = 0, 1, ...
        self._others = [[j for j in range(self.n_entities) if j != i] for i in range(self.n_agents)]

    # ------------------------------------------------------------------ state
    def load(self, index: Sequence[int] | None = None) -> None:
        """Take over the state of worlds ``index`` (default: all) after a ``reset_world``.

        The arrays copy each entity's ``p_pos`` and ``p_vel``, and the entities' states then
        become views of the arrays, so mpe2's objects always show the current state.
        """
        for w in range(len(self.worlds)) if index is None else index:
            world = self.worlds[w]
            for e, entity in enumerate(world.agents + world.landmarks):
                self.pos[w, e] = entity.state.p_pos
                self.vel[w, e] = entity.state.p_vel
                entity.state.p_pos = self.pos[w, e]
                entity.state.p_vel = self.vel[w, e]

    # -------------------------------------------------------------------- step
    @staticmethod
    def _norm(d: np.ndarray) -> np.ndarray:
        sq = d * d
        return np.sqrt(sq[..., 0] + sq[..., 1])

    def step(self, u: np.ndarray) -> None:
        """``World.step`` of every world; ``u``: the agents' action forces ``[worlds, agents, 2]``."""
        A = self.n_agents
        pos, vel = self.pos, self.vel
        force = u + 0.0  # apply_action_force: u + noise, the noise 0.0
        d = pos[:, :A, None, :] - pos[:, None, :, :]  # [W, A, E, 2]: p_i - p_j
        with np.errstate(divide="ignore", invalid="ignore"):  # i == j, never used
            dist = self._norm(d)
            dist_min = self.size[:A, None] + self.size[None, :]
            k = self.contact_margin
            penetration = np.logaddexp(0, -(dist - dist_min) / k) * k
            push = self.contact_force * d / dist[..., None] * penetration[..., None]
        for i, others in enumerate(self._others):
            f = force[:, i]
            for j in others:
                f = push[:, i, j] + f
            force[:, i] = f
        # integrate_state (agents only: landmarks do not move)
        pos[:, :A] += vel[:, :A] * self.dt
        v = vel[:, :A] * (1 - self.damping)
        v += force * self.dt  # (force / mass) with mass 1.0
        speed = np.sqrt(np.square(v[..., 0]) + np.square(v[..., 1]))
        over = speed > self.max_speed
        if over.any():
            with np.errstate(divide="ignore", invalid="ignore"):  # speed 0 is never over
                clamped = v / speed[..., None] * self.max_speed[:, None]
            v = np.where(over[..., None], clamped, v)
        vel[:, :A] = v

    # ----------------------------------------------------------------- rewards
    def rewards(self) -> np.ndarray:
        """Every agent's reward after a step, ``[worlds, agents]`` float64."""
        A, H = self.n_agents, self.n_adv
        pos = self.pos
        prey_pos, hunter_pos = pos[:, H:A], pos[:, :H]
        dist = self._norm(prey_pos[:, :, None, :] - hunter_pos[:, None, :, :])  # [W, prey, H]
        caught = dist < (self.size[H:A, None] + self.size[None, :H])
        out = np.empty((pos.shape[0], A))
        # hunters: +10 per (prey, hunter) collision, then their shaping hunter by hunter
        rew = 10.0 * caught.sum(axis=(1, 2))
        if self.scenario.shape_adversary_rew:
            nearest = dist.min(axis=1)  # [W, H]: each hunter's nearest prey
            for h in range(H):
                rew = rew - 0.1 * nearest[:, h]
        out[:, :H] = rew[:, None]
        # prey: -10 per hunter touching it, the boundary penalty per axis, then the shaping
        rew = 0.0 - 10.0 * caught.sum(axis=2)  # [W, prey]
        for p in range(2):
            rew = rew - self._bound(np.abs(prey_pos[..., p]))
        if self.scenario.shape_agent_rew:
            for h in range(H):
                rew = rew + 0.1 * dist[:, :, h]
        out[:, H:] = rew
        return out

    @staticmethod
    def _bound(x: np.ndarray) -> np.ndarray:
        out = np.where(x < 0.9, 0.0, (x - 0.9) * 10)
        for idx in zip(*np.nonzero(x >= 1.0), strict=True):  # rare: out of the arena
            out[idx] = min(np.exp(2 * x[idx] - 2), 10)
        return out

    # ------------------------------------------------------------- observations
    def observations(self, bunkers: Sequence) -> tuple[np.ndarray, np.ndarray]:
        """The hunters' and the prey's observations, ``[worlds, n, dim]`` float64 each.

        ``bunkers``: each world's bunker (a :class:`~ace_torchrl.envs.Region` or ``None``).
        """
        A, H = self.n_agents, self.n_adv
        pos, vel = self.pos, self.vel
        W = pos.shape[0]
        rows = []
        hidden = self._hidden(bunkers)  # [W, A]
        landmarks = pos[:, A:]
        for i in range(A):
            others = [o for o in range(A) if o != i]
            rel_pos = pos[:, others] - pos[:, i : i + 1]  # [W, A-1, 2]
            prey_others = [o for o in others if o >= H]
            other_vel = vel[:, prey_others].copy()
            if hidden is not None:
                rel_pos[hidden[:, others]] = 0.0
                other_vel[hidden[:, prey_others]] = 0.0
            parts = [
                vel[:, i],
                pos[:, i],
                (landmarks - pos[:, i : i + 1]).reshape(W, -1),
                rel_pos.reshape(W, -1),
                other_vel.reshape(W, -1),
            ]
            rows.append(np.concatenate(parts, axis=1))
        return np.stack(rows[:H], axis=1), np.stack(rows[H:], axis=1)

    def _hidden(self, bunkers: Sequence) -> np.ndarray | None:
        if all(b is None for b in bunkers):
            return None
        pos = self.pos[:, : self.n_agents]
        lo = np.array([b.low if b is not None else (np.inf, np.inf) for b in bunkers])
        hi = np.array([b.high if b is not None else (-np.inf, -np.inf) for b in bunkers])
        x, y = pos[..., 0], pos[..., 1]
        return (
            (lo[:, None, 0] <= x)
            & (x <= hi[:, None, 0])
            & (lo[:, None, 1] <= y)
            & (y <= hi[:, None, 1])
        )
