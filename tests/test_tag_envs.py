"""Behaviour both backends share: spawns, phase changes, specs, seeds, bookkeeping keys."""

from __future__ import annotations

import pytest
import torch
from conftest import inside, positions
from torchrl.envs.utils import check_env_specs

from ace_torchrl.envs import GROUPS, Phase, Region, make_tag_env

BOXED = Phase(
    hunters=Region((0.3, 0.3), (0.9, 0.9)),
    prey=Region((-1.0, -1.0), (-0.5, -0.5)),
    obstacles=Region((-0.9, 0.4), (-0.4, 0.9)),
    name="all boxed",
)
OTHER = Phase(
    hunters=Region((-0.9, -0.9), (-0.6, -0.2)),
    prey=Region((0.5, -1.0), (1.0, -0.5)),
    obstacles=Region((0.0, 0.0), (0.2, 0.2)),
    name="other boxes",
)

NUM_ENVS = {"vmas": (1, 7, 64), "mpe": (1, 5)}


def random_actions(env, td, gen):
    for group in ("adversary", "agent"):
        spec = env.full_action_spec[group, "action"]
        u = torch.rand(spec.shape, generator=gen)
        td[group, "action"] = spec.space.low + (spec.space.high - spec.space.low) * u
    return td


def run_episode(env, td, gen):
    """Step one full episode; returns the tensordict after the auto-reset."""
    for _ in range(env.max_steps):
        td = random_actions(env, td, gen)
        _, td = env.step_and_maybe_reset(td)
    return td


def assert_spawned_in(env, phase):
    pos = positions(env)
    for group in GROUPS:
        ok = inside(pos[group], phase.region(group))
        assert ok.all(), f"{group} spawned outside {phase.region(group)}: {pos[group][~ok]}"


@pytest.mark.parametrize("phase_index", [0, 1])
def test_spawns_inside_phase_regions_over_many_resets(backend, phase_index):
    gen = torch.Generator().manual_seed(0)
    for num_envs in NUM_ENVS[backend]:
        env = make_tag_env(backend, num_envs=num_envs, phases=[BOXED, OTHER], seed=3)
        env.set_phase(phase_index)
        td = env.reset()
        assert_spawned_in(env, (BOXED, OTHER)[phase_index])
        for _ in range(3):  # auto-resets inside step_and_maybe_reset
            td = run_episode(env, td, gen)
            assert_spawned_in(env, (BOXED, OTHER)[phase_index])
            assert (td["phase"] == phase_index).all()
            assert (td["step_count"] == 0).all()


def test_set_phase_takes_effect_at_next_reset_not_before(backend):
    gen_a, gen_b = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    env = make_tag_env(backend, num_envs=4, phases=[BOXED, OTHER], seed=5)
    twin = make_tag_env(backend, num_envs=4, phases=[BOXED, OTHER], seed=5)
    td, td_twin = env.reset(), twin.reset()
    for t in range(env.max_steps - 1):
        if t == 10:
            env.set_phase(1)  # mid-episode: nothing may change until the reset
            assert env.phase == 1 and twin.phase == 0
        td = random_actions(env, td, gen_a)
        td_twin = random_actions(twin, td_twin, gen_b)
        _, td = env.step_and_maybe_reset(td)
        _, td_twin = twin.step_and_maybe_reset(td_twin)
        assert (env.active_phases == 0).all() and (td["phase"] == 0).all()
        for group in GROUPS:
            torch.testing.assert_close(positions(env)[group], positions(twin)[group])
    td = random_actions(env, td, gen_a)
    _, td = env.step_and_maybe_reset(td)  # the episode ends: every world resets in phase 1
    assert (env.active_phases == 1).all() and (td["phase"] == 1).all()
    assert_spawned_in(env, OTHER)


def test_partial_reset_respawns_only_the_masked_worlds(backend):
    env = make_tag_env(backend, num_envs=6, phases=[BOXED, OTHER], seed=2)
    td = env.reset()
    before = positions(env)
    env.set_phase(1)
    mask = torch.tensor([True, False, True, False, False, True])
    td["_reset"] = mask.unsqueeze(-1)
    env.reset(td)
    after = positions(env)
    assert env.active_phases.tolist() == [1, 0, 1, 0, 0, 1]
    for group in GROUPS:
        torch.testing.assert_close(after[group][~mask], before[group][~mask])
        assert inside(after[group][mask], OTHER.region(group)).all()


def test_specs_are_identical_across_phases(backend):
    bunker = Phase(bunker=Region((-0.2, -0.2), (0.2, 0.2)))
    envs = [make_tag_env(backend, num_envs=3, phases=p, seed=0) for p in ([BOXED], [OTHER, bunker])]
    assert envs[0].full_observation_spec.zero().shape == envs[1].full_observation_spec.zero().shape
    for a, b in zip(
        envs[0].output_spec.keys(True, True), envs[1].output_spec.keys(True, True), strict=True
    ):
        assert a == b
        assert envs[0].output_spec[a].shape == envs[1].output_spec[b].shape
        assert envs[0].output_spec[a].dtype == envs[1].output_spec[b].dtype
    assert envs[0].full_action_spec == envs[1].full_action_spec
    for env in envs:
        env.set_phase(len(env.phases) - 1)
        check_env_specs(env, seed=0)


def test_same_seed_same_spawns_other_seed_other_spawns(backend):
    def spawns(seed):
        env = make_tag_env(backend, num_envs=4, phases=[BOXED], seed=seed)
        env.reset()
        return positions(env)

    a, b, c = spawns(7), spawns(7), spawns(8)
    for group in GROUPS:
        torch.testing.assert_close(a[group], b[group])
        assert not torch.allclose(a[group], c[group])


def test_set_seed_plays_what_the_seed_builds_and_no_seed_follows_torch(backend):
    # VMAS's constructor resets once before TorchRL's first reset: set_seed(7) then reset()
    # used to play that construction-time draw, not what make_tag_env(seed=7) plays first
    built = make_tag_env(backend, num_envs=4, phases=[BOXED], seed=7)
    built.reset()
    reseeded = make_tag_env(backend, num_envs=4, phases=[BOXED], seed=0)
    reseeded.rollout(3)
    reseeded.set_seed(7)
    reseeded.reset()
    a, b = positions(built), positions(reseeded)
    for group in GROUPS:
        torch.testing.assert_close(a[group], b[group])
    # seed=None draws its spawn seed from torch's generator (on VMAS it was always 0)
    unseeded = []
    for torch_seed in (1, 2):
        torch.manual_seed(torch_seed)
        env = make_tag_env(backend, num_envs=4, phases=[BOXED])
        env.reset()
        unseeded.append(positions(env))
    assert not torch.allclose(unseeded[0][GROUPS[-1]], unseeded[1][GROUPS[-1]])


def test_bookkeeping_keys(backend):
    env = make_tag_env(backend, num_envs=3, phases=[BOXED], seed=0)
    td = env.rollout(2 * env.max_steps, break_when_any_done=False)
    nxt = td["next"]
    truncated = nxt["truncated"].squeeze(-1)
    assert truncated[:, env.max_steps - 1].all() and truncated.sum() == 2 * 3
    assert not nxt["terminated"].any()
    torch.testing.assert_close(nxt["done"], nxt["truncated"] | nxt["terminated"])
    for group in ("adversary", "agent"):
        reward = nxt[group, "reward"]
        n = reward.shape[2]
        expected = reward.reshape(3, 2, env.max_steps, n, 1).cumsum(2).reshape_as(reward)
        torch.testing.assert_close(nxt[group, "episode_reward"], expected)
        torch.testing.assert_close(
            nxt[group, "done"], nxt["done"].unsqueeze(-1).expand(-1, -1, n, 1)
        )
        torch.testing.assert_close(
            nxt[group, "terminated"], nxt["terminated"].unsqueeze(-1).expand(-1, -1, n, 1)
        )
    assert nxt["step_count"][:, : env.max_steps].squeeze(-1).tolist()[0] == list(
        range(1, env.max_steps + 1)
    )


@pytest.mark.parametrize(
    ("build", "words"),
    [
        (lambda: _vmas(continuous_actions="no"), "continuous_actions must be a bool"),
        (lambda: _vmas(mpe_faithful=1), "mpe_faithful must be a bool"),
        (lambda: _vmas(seed=1.5), "seed must be an int >= 0"),
        (lambda: _vmas(seed=2**32), "seed must be below 2\\*\\*32"),
        (lambda: _mpe(seed=1.5), "seed must be an int >= 0"),
        (lambda: _mpe(seed=True), "seed must be an int >= 0"),
    ],
)
def test_the_env_classes_refuse_what_make_tag_env_refuses(build, words):
    """Built directly (not through make_tag_env), they took "no" for continuous actions and
    seed=1.5 for seed 1."""
    with pytest.raises(ValueError, match=words):
        build()


def _vmas(**kwargs):
    from ace_torchrl.envs.vmas_tag import VmasTagEnv

    return VmasTagEnv(num_envs=1, **kwargs)


def _mpe(**kwargs):
    from ace_torchrl.envs.mpe_tag import MPETagEnv

    return MPETagEnv(num_envs=1, **kwargs)
