"""MADDPG on the joint layout: targets, actor updates, resets, the regulariser."""

from __future__ import annotations

import copy as copy_module

import pytest
import torch
from torchrl.data import LazyTensorStorage

from ace_torchrl.data import PackTransitions, ScreenedReplayBuffer
from ace_torchrl.envs import make_tag_env
from ace_torchrl.experiments.maddpg import MADDPG, NonFiniteError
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


def _fill_grads(agent, seed=0):
    gen = torch.Generator().manual_seed(seed)
    for p in agent.actor_params + agent.critic_params:
        p.grad = torch.randn(p.shape, generator=gen) * 3.0


def test_gradient_clipping_is_torchs_per_group_clipping_exactly():
    _, agent, _ = setup()
    _fill_grads(agent)
    expected = []
    for group in agent.optimizer.param_groups:
        grads = [p.grad.clone() for p in group["params"]]
        norm = torch.nn.utils.get_total_norm(grads, foreach=True)
        torch.nn.utils.clip_grads_with_norm_(
            _with_grads(grads), agent.max_grad_norm, norm, foreach=True
        )
        expected += grads
    agent._clip_gradients()
    got = [p.grad for p in agent.actor_params + agent.critic_params]
    assert all(torch.equal(a, b) for a, b in zip(got, expected, strict=True))
    for group in agent.optimizer.param_groups:  # each group on its own, now at the limit
        norm = torch.nn.utils.get_total_norm([p.grad for p in group["params"]])
        assert abs(float(norm) - agent.max_grad_norm) < 1e-4


def test_clipping_leaves_a_group_without_gradients_alone():
    """One loss backpropagated (a critic-only warm-up): torch's clipping passes an empty
    group; ours raised ("Tensor list must have at least one tensor"), and with no gradient
    at all too."""
    _, agent, _ = setup()
    _fill_grads(agent)
    for p in agent.actor_params:
        p.grad = None
    critics = [p.grad.clone() for p in agent.critic_params]
    norm = torch.nn.utils.get_total_norm(critics, foreach=True)
    torch.nn.utils.clip_grads_with_norm_(
        _with_grads(critics), agent.max_grad_norm, norm, foreach=True
    )
    agent._clip_gradients()
    assert all(p.grad is None for p in agent.actor_params)
    assert all(torch.equal(p.grad, c) for p, c in zip(agent.critic_params, critics, strict=True))
    for p in agent.critic_params:
        p.grad = None
    agent._clip_gradients()  # nothing to clip


def _with_grads(grads):
    params = [torch.nn.Parameter(torch.empty_like(g)) for g in grads]
    for p, g in zip(params, grads, strict=True):
        p.grad = g  # the same tensors: clipped in place
    return params


def test_a_non_finite_critic_gradient_raises_before_any_gradient_is_clipped():
    _, agent, _ = setup()
    _fill_grads(agent)
    agent.critic_params[-1].grad[0] = float("inf")
    before = [p.grad.clone() for p in agent.actor_params]
    with pytest.raises(NonFiniteError, match="the gradient of the critics became inf"):
        agent._clip_gradients()
    assert all(torch.equal(p.grad, b) for p, b in zip(agent.actor_params, before, strict=True))


def test_a_non_finite_loss_is_named():
    _, agent, rb = setup()
    with torch.no_grad():
        agent.critic.rest.biases[-1].fill_(float("nan"))
    with pytest.raises(NonFiniteError, match="loss_value became nan"):
        agent.update(rb.sample(32))


def test_the_loss_follows_parameters_that_are_replaced_or_reloaded():
    """The loss reads its parameter tensors once; replacing them (load with assign=True,
    .to(), a deepcopy) must not leave it computing with the old ones."""
    _, agent, rb = setup()
    _, other, _ = setup(seed=1)
    sample = rb.sample(64)
    agent.loss(sample.clone())  # the parameter lists are read here
    agent.loss.load_state_dict(other.loss.state_dict(), assign=True)
    torch.testing.assert_close(
        agent.loss(sample.clone())["loss_actor"], other.loss(sample.clone())["loss_actor"]
    )
    _, fresh, _ = setup(seed=2)
    fresh.loss._leaf_lists()  # read before the copy
    copy = copy_module.deepcopy(fresh.loss)
    with torch.no_grad():
        for p in copy.parameters():
            p.add_(1.0)
    assert not torch.equal(
        copy(sample.clone())["loss_value"], fresh.loss(sample.clone())["loss_value"]
    )
    other.loss.to(torch.float64)
    double = sample.apply(lambda t: t.double() if t.is_floating_point() else t)
    assert other.loss(double)["loss_value"].dtype == torch.float64


@pytest.mark.parametrize(
    ("options", "words"),
    [
        ({"prioritized": True}, "with prioritized"),
        ({"adaptive_weighting": {}}, "adaptive_weighting"),
    ],
)
def test_compile_with_per_sample_weights_says_it_runs_eager(options, words):
    """The compiled update has no per-sample weights: AW and PER took the eager path silently."""
    env = make_tag_env("vmas", num_envs=2, seed=0)
    with pytest.warns(UserWarning, match=rf"compile=True\): .*{words}.* runs eager"):
        MADDPG(env, compile=True, **options)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MADDPG(env, **options)  # eager asked for: nothing to say
