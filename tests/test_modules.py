"""The joint MADDPG networks equal their naive per-agent definitions."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ace_torchrl.envs import make_tag_env
from ace_torchrl.modules import JointActor, JointCritic, JointLayout, JointPolicy, StackedMLP
from ace_torchrl.modules._thin import THIN_FEATURES, ThinBaddbmm, is_thin

LAYOUT = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -1.0, 1.0)


def naive_mlp(x, weights, biases, i):
    """Agent ``i``'s MLP, one layer at a time, from stacked parameters."""
    for k, (w, b) in enumerate(zip(weights, biases, strict=True)):
        x = x @ w[i] + b[i, 0]
        if k < len(weights) - 1:
            x = torch.relu(x)
    return x


def joint_batch(n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 6, 24, generator=g)
    obs[:, 3:, 22:] = 0.0  # prey padding
    return obs, torch.rand(n, 6, 2, generator=g) * 2 - 1, torch.rand(n, 6, 2, generator=g) * 2 - 1


class TestStackedMLP:
    def test_equals_separate_mlps(self):
        torch.manual_seed(0)
        net = StackedMLP(4, 5, 3, num_cells=(7, 6))
        x = torch.randn(4, 10, 5)
        out = net(x)
        for i in range(4):
            torch.testing.assert_close(out[i], naive_mlp(x[i], net.weights, net.biases, i))

    def test_shared_slots_share_parameters(self):
        net = StackedMLP(4, 5, 3, slots=[0, 0, 1, 1])
        x = torch.randn(1, 10, 5).expand(4, -1, -1)
        out = net(x)
        torch.testing.assert_close(out[0], out[1])
        assert not torch.allclose(out[1], out[2])
        with pytest.raises(ValueError, match="slots must have one entry per MLP"):
            StackedMLP(4, 5, 3, slots=[0, 1])


class TestThinBaddbmm:
    """Thin output layers take a faster form with baddbmm's values and gradients."""

    @pytest.mark.parametrize("out", [1, 2, 5, THIN_FEATURES])
    @pytest.mark.parametrize("bias_agents", [4, 1])
    def test_values_and_gradients_equal_baddbmm(self, out, bias_agents):
        g = torch.Generator().manual_seed(out)
        x = torch.randn(4, 33, 7, generator=g, requires_grad=True)
        w = torch.randn(4, 7, out, generator=g, requires_grad=True)
        b = torch.randn(bias_agents, 1, out, generator=g, requires_grad=True)
        upstream = torch.randn(4, 33, out, generator=g)
        fast = ThinBaddbmm.apply(x, w, b)
        grads = torch.autograd.grad(fast, (x, w, b), upstream)
        slow = torch.baddbmm(b, x, w)
        expected = torch.autograd.grad(slow, (x, w, b), upstream)
        torch.testing.assert_close(fast, slow)
        for got, want in zip(grads, expected, strict=True):
            assert got.shape == want.shape
            torch.testing.assert_close(got, want)

    def test_only_thin_layers_take_it(self):
        x, b = torch.zeros(6, 8, 64), torch.zeros(6, 1, 2)
        assert is_thin(b, x, torch.zeros(6, 64, 2))
        assert not is_thin(torch.zeros(6, 1, 64), x, torch.zeros(6, 64, THIN_FEATURES + 1))

    def test_a_thin_hidden_layer_keeps_the_mlp_exact(self):
        torch.manual_seed(0)
        net = StackedMLP(4, 5, 1, num_cells=(3, 9))  # a thin hidden layer, then ReLU
        x = torch.randn(4, 10, 5, requires_grad=True)
        out = net(x)
        out.sum().backward()
        grad = x.grad.clone()
        x.grad = None
        naive = torch.stack([naive_mlp(x[i], net.weights, net.biases, i) for i in range(4)])
        naive.sum().backward()
        torch.testing.assert_close(out, naive)
        torch.testing.assert_close(grad, x.grad)


class TestJointCritic:
    def naive(self, critic, obs, act, behaviour):
        """Critic i over [all real observations, all actions with agent i's own from act]."""
        mask = LAYOUT.obs_mask
        flat_obs = torch.stack([o[mask] for o in obs])  # [B, 138]
        weights = [critic.first.weights[0], *critic.rest.weights]
        biases = [critic.first.biases[0], *critic.rest.biases]
        out = []
        for i in range(6):
            a = act.clone() if behaviour is None else behaviour.clone()
            a[:, i] = act[:, i]
            x = torch.cat([flat_obs, a.flatten(1)], -1)
            out.append(naive_mlp(x, weights, biases, int(critic.first.slots[i])))
        return torch.stack(out, 1)  # [B, 6, 1]

    @pytest.mark.parametrize("with_behaviour", [False, True])
    @pytest.mark.parametrize("share", [False, True])
    def test_equals_the_naive_maddpg_critic(self, with_behaviour, share):
        torch.manual_seed(1)
        critic = JointCritic(LAYOUT, num_cells=(32, 16), share_params=share)
        obs, act, behaviour = joint_batch()
        td = TensorDict({"joint": {"observation": obs, "action": act}}, [16])
        if with_behaviour:
            td["joint", "behaviour_action"] = behaviour
        got = critic(td)["joint", "state_action_value"]
        torch.testing.assert_close(
            got, self.naive(critic, obs, act, behaviour if with_behaviour else None)
        )

    def test_reads_all_150_inputs_and_ignores_padding(self):
        assert LAYOUT.critic_in_features == 150
        critic = JointCritic(LAYOUT)
        obs, act, _ = joint_batch()

        def q(o, a):
            return critic(TensorDict({"joint": {"observation": o, "action": a}}, [16]))[
                "joint", "state_action_value"
            ]

        base = q(obs, act)
        prey_obs = obs.clone()
        prey_obs[:, 4, :5] += 1.0  # a prey's observation changes every hunter's Q
        assert (q(prey_obs, act)[:, :3] - base[:, :3]).abs().min() > 0
        hunter_act = act.clone()
        hunter_act[:, 0] *= -1  # a hunter's action changes every prey's Q
        assert (q(obs, hunter_act)[:, 3:] - base[:, 3:]).abs().min() > 0
        padded = obs.clone()
        padded[:, 3:, 22:] = 5.0  # padding is not an input
        torch.testing.assert_close(q(padded, act), base)

    @pytest.mark.parametrize(
        "groups",
        [
            {"adversary": (3, 24, 2), "agent": (3, 22, 2)},
            {"a": (1, 7, 2), "b": (2, 9, 2), "c": (3, 4, 2)},  # no group is full width
        ],
    )
    def test_real_observations_are_the_unpadded_entries_in_order(self, groups):
        layout = JointLayout(groups, -1.0, 1.0)
        critic = JointCritic(layout)
        obs = torch.randn(5, layout.n_agents, layout.obs_dim)
        rows = torch.cat(critic.real_observations(obs), 1)
        assert torch.equal(rows, obs.reshape(5, -1)[:, layout.obs_mask.reshape(-1)])

    @staticmethod
    def _q(critic, obs, act, behaviour):
        td = TensorDict(
            {"joint": {"observation": obs, "action": act, "behaviour_action": behaviour}},
            [obs.shape[0]],
        )
        return critic(td)["joint", "state_action_value"]

    def test_cached_observation_part_is_never_stale(self):
        critic = JointCritic(LAYOUT)
        obs, act, behaviour = joint_batch()
        with critic.share_observation_part():
            first = self._q(critic, obs, act, behaviour)
            assert len(critic._cache) == 1
            with torch.no_grad():  # a hit: same storage, same weights, nothing to train
                torch.testing.assert_close(self._q(critic, obs.detach(), act, behaviour), first)
            assert len(critic._cache) == 1
            obs[:, 0, 0] += 1.0  # in place: must miss
            assert not torch.allclose(self._q(critic, obs, act, behaviour), first)
            with torch.no_grad():
                critic.first.weights[0].mul_(2.0)  # a new parameter version: must miss
            expected = self.naive(critic, obs, act, behaviour)
            torch.testing.assert_close(self._q(critic, obs, act, behaviour), expected)
        assert not critic._cache  # dropped on leaving

    def test_outside_sharing_every_call_computes_afresh(self):
        """A fused optimiser changes parameters without bumping their version counters:
        outside ``share_observation_part`` nothing is reused, so a step is always seen."""
        critic = JointCritic(LAYOUT)
        obs, act, behaviour = joint_batch()
        opt = torch.optim.Adam(critic.parameters(), lr=0.1, fused=True)
        self._q(critic, obs, act, behaviour).sum().backward()
        opt.step()
        assert not critic._cache
        expected = self.naive(critic, obs, act, behaviour)
        torch.testing.assert_close(self._q(critic, obs, act, behaviour), expected)

    def test_a_training_call_after_a_no_grad_one_still_trains_the_observation_weights(self):
        critic = JointCritic(LAYOUT)
        obs, act, behaviour = joint_batch()
        grads = []
        for evaluate_first in (False, True):
            critic.zero_grad()
            with critic.share_observation_part():
                if evaluate_first:  # e.g. logging Q on the batch it then trains on
                    with torch.no_grad():
                        self._q(critic, obs, act, behaviour)
                self._q(critic, obs, act, behaviour).sum().backward()
            grads.append(critic.first.weights[0].grad[:, : critic.n_obs].clone())
        assert grads[0].abs().sum() > 0
        torch.testing.assert_close(grads[1], grads[0])

    def test_actor_gradient_only_through_the_own_action(self):
        critic = JointCritic(LAYOUT)
        obs, act, behaviour = joint_batch()
        act = act.requires_grad_()
        td = TensorDict(
            {"joint": {"observation": obs, "action": act, "behaviour_action": behaviour}}, [16]
        )
        q = critic(td)["joint", "state_action_value"]
        for i in range(6):
            (grad,) = torch.autograd.grad(q[:, i].sum(), act, retain_graph=True)
            others = [j for j in range(6) if j != i]
            assert grad[:, others].abs().max() == 0 and grad[:, i].abs().max() > 0


class TestJointActorAndPolicy:
    def test_agents_act_on_their_own_observation_only(self):
        actor = JointActor(LAYOUT)
        obs, _, _ = joint_batch()
        base = actor(obs)
        moved = obs.clone()
        moved[:, 2] += 1.0
        diff = (actor(moved) - base).abs().amax((0, 2))
        assert diff[2] > 0 and diff[[0, 1, 3, 4, 5]].max() == 0
        assert ((base >= -1) & (base <= 1)).all()

    def test_actions_are_the_bounds_affine_map_of_tanh_exactly(self):
        layout = JointLayout({"adversary": (3, 24, 2), "agent": (3, 22, 2)}, -2.0, 3.0)
        actor = JointActor(layout)
        y = actor(torch.randn(64, 6, 24) * 3)
        pre = actor.last_preactivation.transpose(0, 1)
        assert torch.equal(y, -2.0 + torch.tensor(5.0) * (torch.tanh(pre) + 1) * 0.5)

    def test_the_strided_observations_give_the_contiguous_copys_values_and_gradients(self):
        # the actor reads [B, N, D] observations as a [N, B, D] view, without a copy
        torch.manual_seed(0)
        actor = JointActor(LAYOUT)
        obs = torch.randn(256, 6, 24)
        y = actor(obs)
        y.pow(2).sum().backward()
        grads = [p.grad.clone() for p in actor.parameters()]
        actor.zero_grad()
        x = obs.transpose(0, 1).contiguous()
        pre = actor.mlp(x)
        ref = actor.low + actor.scale * (torch.tanh(pre).transpose(0, 1) + 1) * 0.5
        ref.pow(2).sum().backward()
        assert torch.equal(y, ref)
        for grad, p in zip(grads, actor.parameters(), strict=True):
            assert torch.equal(grad, p.grad)

    def test_deepcopy_and_pickle_after_a_training_call(self):
        import copy
        import pickle

        actor = JointActor(LAYOUT)
        obs, _, _ = joint_batch()
        actor(obs).sum().backward()  # last_preactivation now carries its autograd graph
        for twin in (copy.deepcopy(actor), pickle.loads(pickle.dumps(actor))):
            assert twin.last_preactivation is None
            torch.testing.assert_close(twin(obs), actor(obs))
        assert actor.last_preactivation is not None

    def test_from_env_refuses_bounds_that_differ_between_groups_or_dimensions(self):
        from torchrl.data import Bounded, Composite, Unbounded

        class Env:  # the two specs from_env reads
            def __init__(self, highs):
                self.full_action_spec = Composite(
                    {
                        g: Composite({"action": Bounded(-h, h, shape=(2, 2))}, shape=(2,))
                        for g, h in highs.items()
                    }
                )
                self.full_observation_spec = Composite(
                    {
                        g: Composite({"observation": Unbounded(shape=(2, 4))}, shape=(2,))
                        for g in highs
                    }
                )

        layout = JointLayout.from_env(Env({"a": 2.0, "b": 2.0}))
        assert (layout.action_low, layout.action_high) == (-2.0, 2.0)
        with pytest.raises(ValueError, match=r"a: low \(-0.5,\), high \(0.5,\), b: low"):
            JointLayout.from_env(Env({"a": 0.5, "b": 2.0}))
        per_dim = Env({"a": 1.0})
        per_dim.full_action_spec["a", "action"] = Bounded(
            torch.tensor([-1.0, -2.0]).expand(2, 2), torch.tensor([1.0, 2.0]).expand(2, 2)
        )
        with pytest.raises(ValueError, match="the same scalar action bounds"):
            JointLayout.from_env(per_dim)

    def test_bounds_follow_the_layout(self):
        layout = JointLayout({"adversary": (3, 24, 5), "agent": (3, 22, 5)}, 0.0, 1.0)
        y = JointActor(layout)(torch.randn(64, 6, 24) * 10)
        assert y.min() >= 0 and y.max() <= 1

    def test_layout_from_env_and_transitions(self, backend):
        env = make_tag_env(backend, num_envs=3, seed=0)
        layout = JointLayout.from_env(env)
        assert layout.sizes == {"adversary": 3, "agent": 3} and layout.obs_dim == 24
        policy = JointPolicy(JointActor(layout))
        with torch.no_grad():
            batch = env.rollout(4, policy)
        joint = layout.joint_transitions(batch)
        assert joint["joint", "observation"].shape == (3, 4, 6, 24)
        torch.testing.assert_close(
            joint["joint", "observation"][..., 3:, :22], batch["agent", "observation"]
        )
        assert (joint["joint", "observation"][..., 3:, 22:] == 0).all()
        torch.testing.assert_close(
            joint["next", "joint", "reward"][..., :3, :], batch["next", "adversary", "reward"]
        )
        torch.testing.assert_close(
            layout.split(joint["joint", "action"])["agent"], batch["agent", "action"]
        )

    def test_random_groups(self):
        env = make_tag_env("vmas", num_envs=64, seed=0)
        layout = JointLayout.from_env(env)
        policy = JointPolicy(JointActor(layout), random_groups=["agent"])
        td = policy(env.reset())
        prey = td["agent", "action"]
        assert prey.std() > 0.4  # uniform in [-1, 1]: std 0.577
        with pytest.raises(ValueError, match="are not groups"):
            JointPolicy(JointActor(layout), random_groups=["prey"])
