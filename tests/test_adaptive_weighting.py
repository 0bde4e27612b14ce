"""Adaptive Weighting: the weight modes, the reward benchmark, the DDPGLoss wrapper."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from conftest import group_ddpg_loss
from tensordict import TensorDict
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import DDPGLoss, DQNLoss, SoftUpdate

from ace_torchrl.envs import make_tag_env
from ace_torchrl.objectives import AdaptiveWeightingLoss, RewardBenchmark, adaptive_weights


# ----------------------------------------------------------------------------- weights
class TestWeights:
    def test_paper_inside_range(self):
        w, redrawn = adaptive_weights(torch.tensor([3.0, 1.0, 0.5]), 1.0, "paper")
        torch.testing.assert_close(w, torch.tensor([0.5, 0.0, -1 / 3]))
        assert not redrawn.any()

    def test_paper_redraws_out_of_range(self):
        gen = torch.Generator().manual_seed(0)
        # (r - m)/(r + m) with m = 1: r = -3 -> 2 (> 1), r = -0.5 -> -3 (< -1)
        reward = torch.tensor([-3.0] * 500 + [-0.5] * 500)
        w, redrawn = adaptive_weights(reward, 1.0, "paper", generator=gen)
        assert redrawn.all()
        assert ((w[:500] > 0) & (w[:500] < 1)).all() and ((w[500:] < 0) & (w[500:] > -1)).all()
        assert abs(w[:500].mean().item() - 0.5) < 0.05  # U(0, 1)

    def test_paper_zero_or_non_finite_denominator_by_sign(self):
        gen = torch.Generator().manual_seed(1)
        reward = torch.tensor([-2.0, 2.0, 0.0, float("inf")])
        w, redrawn = adaptive_weights(reward, 2.0, "paper", generator=gen)  # r + m = 0 for -2
        assert -1 < w[0] < 0 and redrawn[0]  # d = -4 < 0
        assert w[1] == 0 and not redrawn[1]
        w0, r0 = adaptive_weights(torch.tensor([0.0]), 0.0, "paper")  # 0/0, d = 0
        assert w0.item() == 0 and not r0.any()
        assert 0 < w[3] < 1 and redrawn[3]  # inf/inf, d > 0

    def test_one_plus_is_one_more_than_paper(self):
        reward = torch.linspace(-3, 3, 61)
        g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
        paper, _ = adaptive_weights(reward, 1.5, "paper", generator=g1)
        one_plus, _ = adaptive_weights(reward, 1.5, "one_plus", generator=g2)
        torch.testing.assert_close(one_plus, 1 + paper)
        assert ((one_plus >= 0) & (one_plus <= 2)).all()

    def test_normalized_is_sign_correct_for_negative_rewards(self):
        # prey rewards are negative: -5 beats a benchmark of -10
        w, redrawn = adaptive_weights(torch.tensor([-5.0, -15.0, -10.0]), -10.0, "normalized")
        torch.testing.assert_close(w, torch.tensor([5 / 15, -5 / 25, 0.0]))
        assert not redrawn.any()
        paper, _ = adaptive_weights(torch.tensor([-5.0]), -10.0, "paper")
        assert paper.item() < 0  # the paper's formula gets the sign wrong here

    def test_unknown_mode(self):
        with pytest.raises(
            ValueError, match=r"mode must be one of \['paper', 'one_plus', 'normalized'\]"
        ):
            adaptive_weights(torch.zeros(2), 0.0, "softmax")


# --------------------------------------------------------------------------- benchmark
class TestRewardBenchmark:
    def test_refreshes_every_m_episodes_over_the_last_m(self):
        b = RewardBenchmark(m=4)
        assert not b.add_episodes(torch.tensor([1.0, 2.0, 3.0]), 1)
        assert b.value is None
        assert b.add_episodes(torch.tensor([4.0, 5.0]), 1)  # 5 seen, refresh on the last 4
        assert b.value == pytest.approx(3.5)
        assert not b.add_episodes(torch.tensor([100.0]), 1)  # 1 since refresh: unchanged
        assert b.value == pytest.approx(3.5)
        assert b.add_episodes(torch.tensor([0.0, 0.0, 0.0]), 1)  # 1 + 3 = 4 since the refresh
        assert b.value == pytest.approx(25.0)  # mean of [100, 0, 0, 0]

    def test_per_step_means(self):
        b = RewardBenchmark(m=2)
        b.add_episodes(torch.tensor([25.0, 10.0]), torch.tensor([25, 5]))
        assert b.value == pytest.approx((1.0 + 2.0) / 2)

    def test_on_change_restarts(self):
        b = RewardBenchmark(m=2)
        b.add_episodes(torch.tensor([1.0, 1.0]), 1)
        b.on_change()
        assert b.value is None and b.episodes_since_change == 0 and b.num_changes == 1
        b.add_episodes(torch.tensor([3.0]), 1)
        assert b.value is None  # not the old phase's benchmark, not one episode's

    def test_update_from_an_env_batch(self):
        env = make_tag_env("vmas", num_envs=6, seed=0)
        batch = env.rollout(25)
        b = RewardBenchmark(m=6)
        assert b.update(batch, "adversary")
        expected = batch["next", "adversary", "reward"].mean(-2).sum(1).mean() / 25
        assert b.value == pytest.approx(expected.item(), rel=1e-5)

    @pytest.mark.parametrize("m", [0, -1, 2.0, True])
    def test_bad_m(self, m):
        with pytest.raises(ValueError, match="m must be an int >= 1"):
            RewardBenchmark(m)

    def test_state_round_trip(self):
        b = RewardBenchmark(m=3)
        b.add_episodes(torch.tensor([1.0, 2.0, 3.0, 4.0]), 2)
        c = RewardBenchmark(m=1)
        c.load_state_dict(b.state_dict())
        assert c.state_dict() == b.state_dict()


# ------------------------------------------------------------------------------- loss
class Q(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(
            torch.nn.Linear(5, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)
        )

    def forward(self, obs, act):
        return self.net(torch.cat([obs, act], -1))


def single_agent_ddpg(seed: int = 0) -> DDPGLoss:
    """A single-agent DDPGLoss with its SoftUpdate (kept as ``loss.updater``)."""
    torch.manual_seed(seed)
    actor = Actor(torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Tanh()))
    loss = DDPGLoss(actor, ValueOperator(Q(), in_keys=["observation", "action"]), delay_actor=True)
    loss.updater = SoftUpdate(loss, tau=0.5)
    return loss


def single_agent_batch(n: int = 32, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, 3, generator=g),
            "action": torch.randn(n, 2, generator=g),
            "next": {
                "observation": torch.randn(n, 3, generator=g),
                "reward": torch.randn(n, 1, generator=g),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def grads(module) -> list[torch.Tensor]:
    return [p.grad.clone() for p in module.parameters() if p.grad is not None]


class TestAdaptiveWeightingLoss:
    def test_inactive_equals_ddpg_exactly(self):
        ddpg = single_agent_ddpg()
        aw = AdaptiveWeightingLoss(ddpg, m=4)
        td = single_agent_batch()
        ref = ddpg(td.clone())
        (ref["loss_actor"] + ref["loss_value"]).backward()
        ref_grads = grads(ddpg)
        ddpg.zero_grad()
        out = aw(td.clone())
        (out["loss_actor"] + out["loss_value"]).backward()
        assert not aw.active and not bool(out["aw_active"])
        for key in ("loss_actor", "loss_value"):
            torch.testing.assert_close(out[key], ref[key], rtol=0, atol=0)
        for a, b in zip(grads(aw), ref_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)

    def test_active_actor_loss_is_the_weighted_mean(self):
        ddpg = single_agent_ddpg()
        aw = AdaptiveWeightingLoss(ddpg, mode="normalized", m=2)
        aw.on_change()
        aw.benchmark.add_episodes(torch.tensor([5.0, -5.0, 12.5]), 25)
        td = single_agent_batch()
        per_sample_loss = copy.deepcopy(ddpg)
        per_sample_loss.reduction = "none"
        per_sample, _ = per_sample_loss.loss_actor(td.clone())
        w = aw.weights(td["next", "reward"].squeeze(-1))
        out = aw(td.clone())
        torch.testing.assert_close(out["loss_actor"], (w * per_sample).mean())
        torch.testing.assert_close(
            out["loss_value"], ddpg(td.clone())["loss_value"], rtol=0, atol=0
        )
        assert bool(out["aw_active"]) and out["aw_benchmark"].item() == pytest.approx(
            aw.benchmark.value
        )
        torch.testing.assert_close(out["weight_mean"], w.mean())
        torch.testing.assert_close(out["weight_abs_mean"], w.abs().mean())
        assert ddpg.reduction == "mean"  # restored
        # one optimiser step through the wrapper, then SoftUpdate built on the wrapped loss
        before = ddpg.target_actor_network_params.clone()
        (out["loss_actor"] + out["loss_value"]).backward()
        torch.optim.SGD(aw.parameters(), lr=0.1).step()
        ddpg.updater.step()
        online, target = ddpg.actor_network_params, ddpg.target_actor_network_params
        for key in before.keys(True, True):
            torch.testing.assert_close(target[key], 0.5 * before[key] + 0.5 * online[key].detach())

    def test_paper_mode_reports_redraws(self):
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), mode="paper", m=1, seed=3)
        aw.on_change()
        aw.benchmark.add_episodes(torch.tensor([0.5]), 1)
        td = single_agent_batch()
        td["next", "reward"] = torch.full((32, 1), -2.0)  # (-2.5)/(-1.5) > 1: all redrawn
        out = aw(td)
        assert out["weight_redrawn_frac"].item() == 1.0
        assert 0 < out["weight_mean"].item() < 1

    def test_no_benchmark_yet_means_plain_ddpg(self):
        ddpg = single_agent_ddpg()
        aw = AdaptiveWeightingLoss(ddpg, m=100)
        aw.on_change()
        td = single_agent_batch()
        out = aw(td.clone())
        assert aw.active and math.isnan(out["aw_benchmark"].item())
        torch.testing.assert_close(
            out["loss_actor"], ddpg(td.clone())["loss_actor"], rtol=0, atol=0
        )

    def test_switches_off_by_duration_and_by_criterion(self):
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), m=2, max_duration=4)
        aw.on_change()
        aw.benchmark.add_episodes(torch.ones(3), 1)
        aw(single_agent_batch())
        assert aw.active
        aw.benchmark.add_episodes(torch.ones(1), 1)
        aw(single_agent_batch())
        assert not aw.active
        calls = []
        flag = AdaptiveWeightingLoss(
            single_agent_ddpg(), m=2, stop_criterion=lambda: len(calls) > 1
        )
        flag.on_change()
        for _ in range(3):
            calls.append(1)
            flag(single_agent_batch())
        assert not flag.active
        flag.on_change()
        assert flag.active

    def test_diagnostics_are_not_losses(self):
        out = AdaptiveWeightingLoss(single_agent_ddpg())(single_agent_batch())
        losses = {k for k in out.keys() if k.startswith("loss")}
        assert losses == {"loss_actor", "loss_value"}
        assert {
            "aw_active",
            "aw_benchmark",
            "weight_mean",
            "weight_abs_mean",
            "weight_redrawn_frac",
        } <= set(out.keys())

    def test_never_touches_priority_weight(self):
        ddpg = single_agent_ddpg()
        ddpg.use_prioritized_weights = False
        aw = AdaptiveWeightingLoss(ddpg, m=1)
        aw.on_change()
        aw.benchmark.add_episodes(torch.tensor([0.0]), 1)
        td = single_agent_batch()
        out = aw(td)
        assert "priority_weight" not in td.keys() and "priority_weight" not in out.keys()

    def test_state_dict_round_trip(self):
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), mode="paper", m=2, seed=7)
        aw.on_change()
        aw.benchmark.add_episodes(torch.tensor([1.0, 3.0]), 1)
        other = AdaptiveWeightingLoss(single_agent_ddpg(seed=1), mode="normalized", m=5)
        other.load_state_dict(aw.state_dict())
        assert other.active and other.mode == "paper" and other.benchmark.value == 2.0
        reward = -torch.ones(64)  # all redrawn: the generators must agree
        torch.testing.assert_close(other.weights(reward), aw.weights(reward))
        td = single_agent_batch()
        torch.testing.assert_close(other(td.clone())["loss_value"], aw(td.clone())["loss_value"])

    def test_multi_agent_group_with_soft_update(self):
        env = make_tag_env("vmas", num_envs=16, seed=0)
        ddpg = group_ddpg_loss(env, "agent")
        updater = SoftUpdate(ddpg, tau=0.5)
        aw = AdaptiveWeightingLoss(ddpg, mode="normalized", m=16)
        assert aw.tensor_keys.reward == ("agent", "reward")  # follows the wrapped loss
        batch = env.rollout(25).reshape(-1)
        aw.on_change()
        assert aw.benchmark.update(batch.reshape(16, 25), "agent")
        target_before = ddpg.target_value_network_params.clone()
        opt = torch.optim.Adam(aw.parameters(), lr=1e-2)
        for _ in range(3):
            out = aw(batch[:64].clone())
            (out["loss_actor"] + out["loss_value"]).backward()
            opt.step()
            opt.zero_grad()
            updater.step()
        assert bool(out["aw_active"]) and out["weight_abs_mean"].item() > 0
        moved = (ddpg.target_value_network_params - target_before).abs().sum()
        assert sum(v.sum() for v in moved.values(True, True)) > 0
        # per-agent weights line up with [B, n_agents] per-sample losses
        w = aw.weights(batch["next", "agent", "reward"][:64].squeeze(-1))
        assert w.shape == (64, 3)

    def test_reward_key_can_be_set(self):
        env = make_tag_env("vmas", num_envs=4, seed=0)
        ddpg = group_ddpg_loss(env, "adversary")
        aw = AdaptiveWeightingLoss(ddpg, m=1)
        aw.set_keys(reward=("agent", "reward"))
        assert ("next", "agent", "reward") in aw.in_keys
        with pytest.raises(ValueError, match="is not an accepted tensordict key"):
            aw.set_keys(rewards="x")


class TestBadInput:
    def test_wrapped_module_must_be_ddpg(self):
        with pytest.raises(
            TypeError, match=r"loss must be a torchrl\.objectives\.DDPGLoss, got Linear"
        ):
            AdaptiveWeightingLoss(torch.nn.Linear(2, 2))
        with pytest.raises(TypeError, match="got DQNLoss"):
            AdaptiveWeightingLoss(DQNLoss(torch.nn.Linear(3, 4), action_space="one-hot"))

    @pytest.mark.parametrize(
        "kw, exc, words",
        [
            ({"mode": "Paper"}, ValueError, "mode must be one of"),
            ({"m": 0}, ValueError, "m must be an int >= 1"),
            ({"max_duration": 0}, ValueError, "max_duration must be an int >= 1"),
            ({"benchmark": 5}, TypeError, "benchmark must be a RewardBenchmark"),
            ({"stop_criterion": 3}, TypeError, "stop_criterion must be callable"),
            ({"eps": 0}, ValueError, "eps must be a number > 0"),
        ],
    )
    def test_options(self, kw, exc, words):
        with pytest.raises(exc, match=words):
            AdaptiveWeightingLoss(single_agent_ddpg(), **kw)
