"""VMAS backend: stock-compatible observations, the lean step, MPE physics, the bunker."""

from __future__ import annotations

import pytest
import torch
from vmas.scenarios.mpe.simple_tag import Scenario as StockTag

from ace_torchrl.envs import Phase, Region, VmasTagEnv
from ace_torchrl.envs.vmas_tag import mpe_boundary_penalty

BUNKER = Region((-0.2, -0.2), (0.2, 0.2))


def stock_observations(env) -> dict[str, torch.Tensor]:
    """VMAS's own simple_tag observation (parent class), stacked per group."""
    sc = env.scenario
    world = env._env.world
    obs = {True: [], False: []}
    for agent in world.agents:
        obs[agent.adversary].append(StockTag.observation(sc, agent))
    return {"adversary": torch.stack(obs[True], 1), "agent": torch.stack(obs[False], 1)}


def our_observations(env) -> dict[str, torch.Tensor]:
    env.scenario._obs_cache = None
    teams = env.scenario.observe_teams()
    return {"adversary": teams[True], "agent": teams[False]}


def place(env, agent_index: int, xy: tuple[float, float], world_index: int | None = None):
    agent = env._env.world.agents[agent_index]
    pos = agent.state.pos.clone()
    if world_index is None:
        pos[:] = torch.tensor(xy)
    else:
        pos[world_index] = torch.tensor(xy)
    agent.set_pos(pos, batch_index=None)


@pytest.mark.parametrize("mpe_faithful", [False, True])
@pytest.mark.parametrize("observe_same_team", [True, False])
def test_observations_equal_vmas_simple_tag_without_bunker(mpe_faithful, observe_same_team):
    env = VmasTagEnv(
        num_envs=16, seed=0, mpe_faithful=mpe_faithful, observe_same_team=observe_same_team
    )
    td = env.reset()
    for _ in range(5):
        td = env.step(env.rand_action(td))["next"]
        for group, expected in stock_observations(env).items():
            torch.testing.assert_close(td[group, "observation"], expected, rtol=0, atol=0)


def test_lean_step_equals_vmas_environment_step():
    """The fast path ends in exactly the state VMAS's own Environment.step produces."""
    fast = VmasTagEnv(num_envs=32, seed=4, mpe_faithful=True)
    slow = VmasTagEnv(num_envs=32, seed=4, mpe_faithful=True)
    slow._fast_step = False
    assert fast._fast_step
    gen = torch.Generator().manual_seed(0)
    td_f, td_s = fast.reset(), slow.reset()
    for _ in range(60):  # crosses one episode boundary
        actions = {
            g: 2.4 * torch.rand(32, 3, 2, generator=gen) - 1.2 for g in ("adversary", "agent")
        }
        for g, a in actions.items():  # out-of-range actions: both clamp to [-1, 1]
            td_f[g, "action"], td_s[g, "action"] = a, a.clone()
        out_f, td_f = fast.step_and_maybe_reset(td_f)
        out_s, td_s = slow.step_and_maybe_reset(td_s)
        torch.testing.assert_close(out_f["next"], out_s["next"], rtol=0, atol=0)


def test_mpe_faithful_removes_walls_stock_keeps_them():
    for faithful, escapes in ((False, False), (True, True)):
        env = VmasTagEnv(num_envs=1, seed=0, mpe_faithful=faithful)
        td = env.reset()
        place(env, 3, (0.95, 0.0))  # a prey near the right edge, pushed right every step
        for _ in range(10):
            td["adversary", "action"] = torch.zeros(1, 3, 2)
            td["agent", "action"] = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
            td = env.step(td)["next"]
        x = env._env.world.agents[3].state.pos[0, 0].item()
        assert (x > 1.0) == escapes, x


def test_boundary_penalty_is_mpe2s():
    pos = torch.tensor([[0.5, 0.0], [0.95, 0.0], [0.0, -0.99], [1.2, 0.0], [3.0, 0.0], [0.95, 1.2]])
    import math

    def bound(x):
        x = abs(x)
        return 0 if x < 0.9 else (x - 0.9) * 10 if x < 1.0 else min(math.exp(2 * x - 2), 10)

    expected = torch.tensor([bound(x) + bound(y) for x, y in pos.tolist()])
    torch.testing.assert_close(mpe_boundary_penalty(pos), expected)
    env = VmasTagEnv(num_envs=1, seed=0, mpe_faithful=True)
    td = env.reset()
    world = env._env.world
    for i, a in enumerate(world.agents):  # everybody far apart: no collisions
        place(env, i, (-0.9 + 0.35 * i, 0.5) if a.adversary else (1.3, -0.8 + 0.5 * (i - 3)))
    for m in world.landmarks:
        m.set_pos(torch.tensor([[-0.8, -0.8]]), batch_index=None)
    td["adversary", "action"] = torch.zeros(1, 3, 2)
    td["agent", "action"] = torch.zeros(1, 3, 2)
    out = env.step(td)["next"]
    prey_pos = torch.stack([a.state.pos for a in world.agents[3:]], 1)
    torch.testing.assert_close(out["agent", "reward"].squeeze(-1), -mpe_boundary_penalty(prey_pos))


def test_bunker_zeroes_exactly_the_hidden_agents_slots():
    env = VmasTagEnv([Phase(bunker=BUNKER)], num_envs=2, seed=1, mpe_faithful=True)
    env.reset()
    world = env._env.world
    for i in range(6):  # nobody inside, then prey 1 (agent index 4) inside in world 0 only
        place(env, i, (-0.8 + 0.3 * i, 0.7))
    free = our_observations(env)
    for group, expected in stock_observations(env).items():
        torch.testing.assert_close(free[group], expected, rtol=0, atol=0)
    place(env, 4, (0.1, -0.1), world_index=0)
    got, ref = our_observations(env), stock_observations(env)
    # Layout: [vel 2, pos 2, 2 obstacles x 2, 5 others x 2, prey velocities x 2].
    for group, n_self in (("adversary", 3), ("agent", 3)):
        for k in range(n_self):
            me = k if group == "adversary" else 3 + k
            expected = ref[group][:, k].clone()
            if me != 4:
                others = [j for j in range(6) if j != me]
                slot = 8 + 2 * others.index(4)
                expected[0, slot : slot + 2] = 0.0
                prey_seen = [j for j in range(3, 6) if j != me]
                vslot = 8 + 10 + 2 * prey_seen.index(4)
                expected[0, vslot : vslot + 2] = 0.0
            torch.testing.assert_close(got[group][:, k], expected, rtol=0, atol=0)
    # world 1 (prey 1 outside there) is untouched
    for group in ("adversary", "agent"):
        torch.testing.assert_close(got[group][1], ref[group][1], rtol=0, atol=0)
    assert world.agents[4].state.pos[0].tolist() == pytest.approx([0.1, -0.1])


def test_bunker_follows_each_worlds_active_phase():
    env = VmasTagEnv([Phase(), Phase(bunker=BUNKER)], num_envs=2, seed=0, mpe_faithful=True)
    td = env.reset()
    env.set_phase(1)
    td["_reset"] = torch.tensor([[True], [False]])
    env.reset(td)
    for i in range(6):
        place(env, i, (0.0, 0.0) if i == 0 else (-0.8 + 0.3 * i, 0.7))
    hidden = env.scenario.hidden_agents(
        torch.stack([a.state.pos for a in env._env.world.agents], 1)
    )
    assert hidden.tolist() == [[True] + [False] * 5, [False] * 6]


def test_discrete_actions_fall_back_to_vmas_step():
    env = VmasTagEnv(num_envs=4, seed=0, continuous_actions=False)
    assert not env._fast_step
    td = env.rollout(5)
    assert td["next", "agent", "observation"].shape == (4, 5, 3, 22)


def test_counts_and_shapes_follow_parameters():
    env = VmasTagEnv(num_envs=2, num_hunters=2, num_prey=1, num_obstacles=3, seed=0)
    td = env.reset()
    assert env.entity_counts == {"hunters": 2, "prey": 1, "obstacles": 3}
    # hunters: 4 + 2*3 obstacles + 2*2 others + 2*1 prey vel = 16; prey: 4 + 6 + 4 + 0 = 14
    assert td["adversary", "observation"].shape == (2, 2, 16)
    assert td["agent", "observation"].shape == (2, 1, 14)


@pytest.mark.parametrize("bound", [0.5, 2.0])
def test_a_bound_the_spawns_cannot_follow_is_refused(bound):
    """Walls at bound 0.5 with agents spawned all over [-1, 1] before."""
    with pytest.raises(ValueError, match=r"bound must be 1\.0"):
        VmasTagEnv(num_envs=2, seed=0, mpe_faithful=False, bound=bound)
    VmasTagEnv(num_envs=2, seed=0, mpe_faithful=False, bound=1.0)  # the default is fine


def test_respawns_at_catch_follow_the_env_seed_not_torchs():
    # VMAS draws them from torch's global generator: the same seed and actions gave another
    # rollout under another torch.manual_seed
    def rollout(torch_seed, respawn=True):
        env = VmasTagEnv(num_envs=256, seed=0, mpe_faithful=True, respawn_at_catch=respawn)
        td = env.reset()
        gen = torch.Generator().manual_seed(5)
        torch.manual_seed(torch_seed)
        seen = []
        for _ in range(25):
            for group in ("adversary", "agent"):
                shape = env.full_action_spec[group, "action"].shape
                td[group, "action"] = torch.rand(shape, generator=gen) * 2 - 1
            td = env.step(td)["next"].clone()
            seen.append(td["agent", "observation"])
        return torch.stack(seen)

    first = rollout(1)
    assert torch.equal(first, rollout(2))
    assert not torch.equal(first, rollout(1, respawn=False))  # prey were caught and respawned
