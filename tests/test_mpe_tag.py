"""mpe2 backend: exactly mpe2 by default, phases through mpe2's own env, shaping, the bunker."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from mpe2 import simple_tag_v3
from mpe2._mpe_utils.simple_env import SimpleEnv
from mpe2.simple_tag.simple_tag import Scenario as StockTag

from ace_torchrl.envs import MPEDynamicTag, MPETagEnv, Phase, Region

BUNKER = Region((-0.2, -0.2), (0.2, 0.2))
NAMES = [f"adversary_{i}" for i in range(3)] + [f"agent_{i}" for i in range(3)]


@pytest.mark.parametrize("seed", [0, 11])
def test_world_zero_plays_exactly_what_mpe2_plays(seed):
    """Same seed, same actions: observations and rewards identical to mpe2's parallel env."""
    stock = simple_tag_v3.parallel_env(
        num_good=3, num_adversaries=3, num_obstacles=2, max_cycles=25, continuous_actions=True
    )
    obs_s, _ = stock.reset(seed=seed)
    env = MPETagEnv(num_envs=3, seed=seed)
    td = env.reset()
    rng = np.random.default_rng(seed)
    for t in range(25):
        for i, name in enumerate(NAMES):
            group, k = ("adversary", i) if i < 3 else ("agent", i - 3)
            np.testing.assert_array_equal(td[group, "observation"][0, k].numpy(), obs_s[name])
        actions = rng.random((6, 5), dtype=np.float32)
        td["adversary", "action"] = torch.from_numpy(np.tile(actions[:3], (3, 1, 1)))
        td["agent", "action"] = torch.from_numpy(np.tile(actions[3:], (3, 1, 1)))
        obs_s, rew_s, _, trunc_s, _ = stock.step({n: actions[i] for i, n in enumerate(NAMES)})
        td = env.step(td)["next"]
        rewards = torch.cat([td["adversary", "reward"][0], td["agent", "reward"][0]]).squeeze(-1)
        np.testing.assert_allclose(rewards.numpy(), [rew_s[n] for n in NAMES], rtol=1e-6)
        assert bool(td["truncated"][0]) == all(trunc_s.values()) == (t == 24)


def test_no_two_seeds_share_a_worlds_spawns():
    # with world seeds seed + i, run seed=1's worlds 0..6 were run seed=0's worlds 1..7
    def spawns(seed):
        obs = MPETagEnv([Phase()], num_envs=8, seed=seed).reset()["agent", "observation"]
        return [tuple(world.reshape(-1).tolist()) for world in obs]

    first, second = spawns(0), spawns(1)
    assert len(set(first) | set(second)) == 16


def test_set_seed_none_draws_from_torchs_generator_as_vmas_does():
    """set_seed(None) reseeded every world as seed 0 before, whatever torch's state."""

    def spawns(torch_seed):
        torch.manual_seed(torch_seed)
        env = MPETagEnv([Phase()], num_envs=2, seed=5)
        env.set_seed(None)
        return env.reset()["agent", "observation"]

    zero = MPETagEnv([Phase()], num_envs=2, seed=0).reset()["agent", "observation"]
    assert not torch.equal(spawns(1), spawns(2)) and not torch.equal(spawns(1), zero)
    assert torch.equal(spawns(1), spawns(1))  # and the same torch state, the same worlds


def test_phases_work_inside_mpe2s_own_env():
    """MPEDynamicTag is a drop-in mpe2 scenario: set_phase applies at SimpleEnv.reset()."""
    box = Region((-1.0, -1.0), (-0.5, -0.5))
    scenario = MPEDynamicTag([Phase(), Phase(prey=box)])
    world = scenario.make_world(num_good=3, num_adversaries=3, num_obstacles=2)
    raw = SimpleEnv(scenario=scenario, world=world, max_cycles=25, continuous_actions=True)
    raw.reset(seed=0)
    scenario.set_phase(1)
    assert world.phase_index == 0
    raw.reset()
    assert world.phase_index == 1
    assert all(box.contains(*a.state.p_pos) for a in scenario.good_agents(world))


def test_shaping_flags_follow_mpe2s_formulas():
    env = MPETagEnv(num_envs=1, seed=3, shape_agent_rew=True, shape_adversary_rew=True)
    plain = MPETagEnv(num_envs=1, seed=3)
    td, td_p = env.reset(), plain.reset()
    for t in (td, td_p):
        t["adversary", "action"] = torch.full((1, 3, 5), 0.5)
        t["agent", "action"] = torch.full((1, 3, 5), 0.5)
    out, out_p = env.step(td)["next"], plain.step(td_p)["next"]
    world = env.worlds[0]
    adv = [a.state.p_pos for a in world.agents[:3]]
    prey = [a.state.p_pos for a in world.agents[3:]]
    hunter_shape = -0.1 * sum(min(np.linalg.norm(p - h) for p in prey) for h in adv)
    prey_shape = [0.1 * sum(np.linalg.norm(p - h) for h in adv) for p in prey]
    np.testing.assert_allclose(
        (out["adversary", "reward"] - out_p["adversary", "reward"]).squeeze().numpy(),
        [hunter_shape] * 3,
        rtol=1e-5,
    )
    np.testing.assert_allclose(
        (out["agent", "reward"] - out_p["agent", "reward"]).squeeze().numpy(), prey_shape, rtol=1e-5
    )


def test_bunker_zeroes_exactly_the_hidden_agents_slots():
    env = MPETagEnv([Phase(bunker=BUNKER)], num_envs=1, seed=0)
    env.reset()
    world = env.worlds[0]
    for i, a in enumerate(world.agents):
        a.state.p_pos = np.array([-0.8 + 0.3 * i, 0.7])
    sc = env.scenario
    for a in world.agents:  # nobody inside: exactly mpe2's observation
        np.testing.assert_array_equal(sc.observation(a, world), StockTag.observation(sc, a, world))
    world.agents[1].state.p_pos = np.array([0.05, 0.1])  # hunter 1 inside
    world.agents[4].state.p_pos = np.array([-0.1, -0.15])  # prey 1 inside
    assert sc.hidden_agents(world) == [False, True, False, False, True, False]
    for me, a in enumerate(world.agents):
        got, ref = sc.observation(a, world), StockTag.observation(sc, a, world)
        expected = ref.copy()
        others = [j for j in range(6) if j != me]
        prey_seen = [j for j in range(3, 6) if j != me]
        for hidden in (1, 4):
            if hidden == me:
                continue
            slot = 8 + 2 * others.index(hidden)
            expected[slot : slot + 2] = 0.0
            if hidden in prey_seen:  # velocities are only observed for prey
                vslot = 18 + 2 * prey_seen.index(hidden)
                expected[vslot : vslot + 2] = 0.0
        np.testing.assert_array_equal(got, expected)


def test_actions_are_clipped_like_mpe2():
    env, twin = MPETagEnv(num_envs=1, seed=1), MPETagEnv(num_envs=1, seed=1)
    td, td_t = env.reset(), twin.reset()
    wild = torch.tensor([[[2.0, -1.0, 3.0, 0.5, -4.0]] * 3])
    td["adversary", "action"], td["agent", "action"] = wild, wild
    td_t["adversary", "action"] = wild.clamp(0, 1)
    td_t["agent", "action"] = wild.clamp(0, 1)
    torch.testing.assert_close(env.step(td)["next"], twin.step(td_t)["next"])


CROWDED = Region((-0.3, -0.3), (0.3, 0.3))


@pytest.mark.parametrize(
    ("phases", "shaped"),
    [
        ([Phase()], False),
        (
            [Phase(prey=CROWDED, hunters=CROWDED), Phase(bunker=Region((-0.2, -0.6), (0.2, 0.2)))],
            True,
        ),
        ("agents_bunker", True),
        ("continuous_1", True),
    ],
)
def test_the_vectorized_step_is_bitwise_mpe2s_world_by_world_step(phases, shaped):
    """Every output key, bit for bit, over three episodes with a change, against mpe2's own
    ``World.step``, rewards and observations stepped world by world; the collisions, the
    speed clamp, the boundary penalty (its exp branch too) and the bunker all happen."""
    from torchrl.envs.utils import step_mdp

    from ace_torchrl.envs import get_preset

    if isinstance(phases, str):
        phases = list(get_preset(phases).phases)
    kw = dict(num_envs=16, seed=5, shape_agent_rew=shaped, shape_adversary_rew=shaped)
    fast, ref = MPETagEnv(phases, **kw), MPETagEnv(phases, vectorized=False, **kw)
    assert fast.vectorized and not ref.vectorized
    td_f, td_r = fast.reset(), ref.reset()
    rng = np.random.default_rng(0)
    drift = rng.random((16, 6, 5), dtype=np.float32)  # each world's agents head somewhere
    seen = {"caught": 0, "clamped": 0, "outside": 0, "hidden": 0}
    for t in range(75):
        if t == 30 and len(phases) > 1:
            fast.set_phase(1)
            ref.set_phase(1)
        act = torch.from_numpy(0.6 * drift + rng.random((16, 6, 5), dtype=np.float32) - 0.3)
        for td in (td_f, td_r):
            td["adversary", "action"], td["agent", "action"] = act[:, :3], act[:, 3:]
        out_f, out_r = fast.step(td_f), ref.step(td_r)
        for key in out_r.keys(True, True):
            assert torch.equal(out_f.get(key), out_r.get(key)), (t, key)
        for w_f, w_r in zip(fast.worlds, ref.worlds, strict=True):
            for a_f, a_r in zip(w_f.agents, w_r.agents, strict=True):
                assert np.array_equal(a_f.state.p_pos, a_r.state.p_pos)
                assert np.array_equal(a_f.state.p_vel, a_r.state.p_vel)
                speed = np.sqrt(np.sum(np.square(a_r.state.p_vel)))
                seen["clamped"] += bool(abs(speed - a_r.max_speed) < 1e-12)
                seen["outside"] += (not a_r.adversary) and bool(np.abs(a_r.state.p_pos).max() >= 1)
            seen["hidden"] += sum(ref.scenario.hidden_agents(w_r))
        seen["caught"] += int((out_r["next", "adversary", "reward"] >= 5).sum())
        td_f, td_r = step_mdp(out_f), step_mdp(out_r)
        if t % 25 == 24:
            td_f, td_r = fast.reset(), ref.reset()
    assert seen["caught"] and seen["clamped"] and seen["outside"], seen
    assert seen["hidden"] or all(p.bunker is None for p in phases), seen


def test_configurations_it_cannot_reproduce_step_world_by_world():
    from ace_torchrl.envs._mpe_batched import supported

    env = MPETagEnv(num_envs=2, seed=0)
    assert supported(env.scenario, env.worlds)
    env.worlds[0].agents[1].u_noise = 0.1  # mpe2 would draw action noise: not reproduced
    assert not supported(env.scenario, env.worlds)
    with pytest.raises(ValueError, match="vectorized must be True or False"):
        MPETagEnv(num_envs=2, vectorized="yes")


def test_a_training_run_on_the_vectorized_step_is_the_world_by_world_run(tmp_path):
    """The same seed trains the same run: every logged value but the clocks, and the final
    cross-play, are identical."""
    import csv
    import json

    from conftest import tiny_config

    from ace_torchrl.experiments import train

    clocks = {"wall_s", "env_steps_per_s"}
    out = {}
    for vec in (True, False):
        cfg = tiny_config(
            tmp_path / str(vec), backend="mpe", eval_every=20, env_options={"vectorized": vec}
        )
        summary = train(cfg).summary
        with open(tmp_path / str(vec) / "metrics.csv") as f:
            rows = [{k: v for k, v in r.items() if k not in clocks} for r in csv.DictReader(f)]
        out[vec] = (rows, json.dumps(summary["final_eval"], sort_keys=True))
    assert len(out[True][0]) == 6 and any(r["eval_TT_hunters"] for r in out[True][0])
    assert out[True] == out[False]
