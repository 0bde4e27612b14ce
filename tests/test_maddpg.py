"""MADDPG on the joint layout: targets, actor updates, resets, the regulariser."""

from __future__ import annotations

import torch
from torchrl.data import LazyTensorStorage

from ace_torchrl.data import PackTransitions, ScreenedReplayBuffer
from ace_torchrl.envs import make_tag_env
from ace_torchrl.experiments.maddpg import MADDPG
from ace_torchrl.modules import JOINT


def setup(seed=0, **kwargs):
    torch.manual_seed(seed)
    env = make_tag_env("vmas", num_envs=16, seed=seed)
    agent = MADDPG(env, num_cells=(32, 32), **kwargs)
    rb = ScreenedReplayBuffer(storage=LazyTensorStorage(5000), transform=PackTransitions())
    with torch.no_grad():
        rb.extend(agent.layout.joint_transitions(env.rollout(25, agent.policy)).reshape(-1))
    return env, agent, rb


def target_values(agent, sample):
    with torch.no_grad():
        td = sample.clone()
        agent.ddpg.value_estimator.value_estimate(
            td, target_params=agent.ddpg._cached_target_params
        )
        return agent.ddpg.value_estimator.value_estimate(
            td, target_params=agent.ddpg._cached_target_params
        )


def test_target_value_uses_every_teams_target_actor():
    _, agent, rb = setup()
    sample = rb.sample(64)
    before = target_values(agent, sample)
    prey_slot = 4  # perturb only the prey's target actors
    with torch.no_grad():
        for key, value in agent.ddpg.target_actor_network_params.items(True, True):
            if "weights" in key and value.dim() == 3:
                value[prey_slot:].add_(0.5)
    after = target_values(agent, sample)
    assert (after[:, :3] - before[:, :3]).abs().max() > 1e-4  # the hunters' targets move


def test_update_trains_actors_and_critics_and_moves_targets():
    _, agent, rb = setup()
    actor_before = [p.detach().clone() for p in agent.actor_params]
    critic_before = [p.detach().clone() for p in agent.critic_params]
    target_before = agent.ddpg.target_value_network_params.clone()
    out = agent.update(rb.sample(128))
    assert out["loss_value"].isfinite() and out["actor_reg"] > 0
    assert all(
        (a - b).abs().max() > 0 for a, b in zip(agent.actor_params, actor_before, strict=True)
    )
    assert all(
        (a - b).abs().max() > 0 for a, b in zip(agent.critic_params, critic_before, strict=True)
    )
    moved = (agent.ddpg.target_value_network_params - target_before).abs()
    assert sum(v.sum() for v in moved.values(True, True) if v.is_floating_point()) > 0


def test_behaviour_actions_are_the_stored_ones():
    _, agent, rb = setup()
    sample = rb.sample(32)
    agent.update(sample)
    torch.testing.assert_close(sample[JOINT, "behaviour_action"], sample[JOINT, "action"])


def test_reset_networks_reinitialises_online_and_targets():
    _, agent, rb = setup()
    for _ in range(3):
        agent.update(rb.sample(128))
    trained = [p.detach().clone() for p in agent.actor_params + agent.critic_params]
    agent.reset_networks()
    fresh = agent.actor_params + agent.critic_params
    assert all((a - b).abs().max() > 0 for a, b in zip(fresh, trained, strict=True))
    for online, target in (
        (agent.ddpg.actor_network_params, agent.ddpg.target_actor_network_params),
        (agent.ddpg.value_network_params, agent.ddpg.target_value_network_params),
    ):
        for key, value in online.items(True, True):
            torch.testing.assert_close(target.get(key), value.detach())
    bound = 1 / 24**0.5  # nn.Linear's init bound for the actors' first layer
    assert agent.actor.mlp.weights[0].abs().max() <= bound


def test_shared_parameters_option():
    _, agent, rb = setup(share_params=True)
    assert agent.actor.mlp.weights[0].shape[0] == 2  # one set per team
    agent.update(rb.sample(64))


def test_state_dict_round_trip():
    _, agent, rb = setup()
    agent.update(rb.sample(64))
    _, other, _ = setup(seed=1)
    other.load_state_dict(agent.state_dict())
    sample = rb.sample(64)
    torch.testing.assert_close(
        other.loss(sample.clone())["loss_value"], agent.loss(sample.clone())["loss_value"]
    )
