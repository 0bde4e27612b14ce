"""make_tag_env: every preset on both backends, TorchRL integration, bad input refused early."""

from __future__ import annotations

import pytest
import torch
from conftest import group_ddpg_loss
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

import ace_torchrl.envs.mpe_tag as mpe_tag
import ace_torchrl.envs.vmas_tag as vmas_tag
from ace_torchrl.envs import PRESETS, ChangeSchedule, MPETagEnv, Phase, VmasTagEnv, make_tag_env


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_and_steps_on_both_backends(name, backend):
    preset = PRESETS[name]
    env = preset.make_env(backend, num_envs=2, seed=0)
    assert isinstance(env, VmasTagEnv if backend == "vmas" else MPETagEnv)
    assert env.phases == preset.phases and env.schedule == preset.schedule
    for p in range(len(preset.phases)):
        env.set_phase(p)
        td = env.rollout(3)
        assert (td["phase"] == p).all()


def test_collector_batches_feed_a_multi_agent_ddpg_loss(backend):
    """Plain TorchRL: Collector -> replay buffer -> DDPGLoss on one group, keys as expected."""
    env = make_tag_env(backend, num_envs=4, seed=0)
    loss = group_ddpg_loss(env, "adversary")
    SoftUpdate(loss, tau=0.01)
    collector = Collector(env, policy=None, frames_per_batch=4 * 25, total_frames=4 * 50)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=32)
    for batch in collector:
        rb.extend(batch.reshape(-1))
    collector.shutdown()
    out = loss(rb.sample())
    assert out["loss_actor"].isfinite() and out["loss_value"].isfinite()
    out["loss_value"].backward()


class _Built(Exception):
    pass


@pytest.fixture
def no_build(monkeypatch):
    """Make any environment construction fail loudly: errors must come before it."""

    def boom(*args, **kwargs):
        raise _Built

    monkeypatch.setattr(vmas_tag.VmasTagEnv, "__init__", boom)
    monkeypatch.setattr(mpe_tag.MPETagEnv, "__init__", boom)


@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(backend="gym"), r"backend must be one of \['vmas', 'mpe'\]"),
        (dict(num_envs=0), "num_envs must be an int >= 1"),
        (dict(num_envs=-3), "num_envs must be an int >= 1"),
        (dict(num_envs=2.0), "num_envs must be an int >= 1"),
        (dict(num_envs=True), "num_envs must be an int >= 1"),
        (dict(max_steps=0), "max_steps must be an int >= 1"),
        (dict(num_prey=0), "num_prey must be an int >= 1"),
        (dict(seed=-1), "seed must be an int >= 0"),
        (dict(seed=2**32), r"seed must be below 2\*\*32 on the vmas backend"),  # numpy's, late
        (dict(phases=[Phase(num_prey=3), Phase(num_prey=2)]), r"phases\[1\]\.num_prey=2 differs"),
        (dict(phases=[Phase()], schedule=ChangeSchedule(10, (5,))), "schedule has 2 phase"),
        (dict(schedule={"num_episodes": 10}), "schedule must be a ChangeSchedule"),
        (dict(shape_prey_rew=True), r"unknown scenario option\(s\) \['shape_prey_rew'\]"),
        (dict(backend="mpe", observe_same_team=False), "unknown scenario option"),
        (dict(backend="mpe", mpe_faithful=False), "mpe_faithful=False is a VMAS option"),
        (dict(mpe_faithful="yes"), "mpe_faithful must be a bool"),
        (dict(shape_agent_rew="False"), r"shape_agent_rew must be a bool .*'False'"),
        (dict(prey_boundary_penalty="off"), "prey_boundary_penalty must be a bool"),
        (dict(backend="mpe", shape_adversary_rew=0), "shape_adversary_rew must be a bool"),
        (dict(device="tpu"), "device must be"),
    ],
)
def test_bad_input_is_refused_before_anything_is_built(no_build, kwargs, words):
    kwargs = dict(kwargs)
    backend = kwargs.pop("backend", "vmas")
    with pytest.raises(ValueError, match=words):
        make_tag_env(backend, **kwargs)


def test_cuda_without_cuda_is_refused(no_build, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="CUDA is not available"):
        make_tag_env("vmas", device="cuda")


def test_env_classes_refuse_unknown_options_and_non_bool_flags_directly():
    # VMAS only warned "passed but not used" about a typo; "False" read as True
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['shape_agent_reward'\]"):
        VmasTagEnv(num_envs=1, shape_agent_reward=True)
    with pytest.raises(ValueError, match="observe_vel must be a bool"):
        VmasTagEnv(num_envs=1, observe_vel="False")
    with pytest.raises(ValueError, match="shape_agent_rew must be a bool"):
        MPETagEnv(num_envs=1, shape_agent_rew="False")


def test_default_phases_follow_the_schedule():
    env = make_tag_env("vmas", num_envs=1, schedule=ChangeSchedule(10, (3, 6)), seed=0)
    assert env.phases == (Phase(), Phase(), Phase())


@pytest.mark.parametrize("name", ["ablation", "agents_bunker"])
def test_env_classes_refuse_bad_counts_directly(name):
    with pytest.raises(ValueError, match="num_envs"):
        VmasTagEnv(num_envs=0)
    with pytest.raises(ValueError, match="num_obstacles"):
        MPETagEnv(num_obstacles=-1)
    with pytest.raises(ValueError, match="phase index must be an int in"):
        PRESETS[name].make_env("vmas", num_envs=1).set_phase(2)


def test_a_cuda_index_beyond_the_machine_is_refused(no_build, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match=r"device='cuda:1' was asked for but this machine has 1"):
        make_tag_env("vmas", device="cuda:1")
