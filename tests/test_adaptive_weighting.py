"""Adaptive Weighting: the DDPGLoss wrapper (its formulas and benchmark have their own files)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from conftest import group_ddpg_loss
from tensordict import TensorDict
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import DDPGLoss, DQNLoss, SoftUpdate

from ace_torchrl.envs import make_tag_env
from ace_torchrl.objectives import AdaptiveWeightingLoss, RewardBenchmark, TeamRewardBenchmarks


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


def robust_aw() -> tuple[DDPGLoss, AdaptiveWeightingLoss]:
    """A single-agent DDPGLoss and its AW wrapper, active, with a two-episode benchmark."""
    ddpg = single_agent_ddpg()
    aw = AdaptiveWeightingLoss(ddpg, mode="robust", m=2)
    aw.on_change()
    aw.benchmark.add_episodes([torch.tensor([0.2, -0.2]), torch.tensor([0.5, 0.0])])
    return ddpg, aw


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
        assert not aw.active and out["aw_active"].item() == 0.0
        for key in ("loss_actor", "loss_value"):
            torch.testing.assert_close(out[key], ref[key], rtol=0, atol=0)
        for a, b in zip(grads(aw), ref_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)

    def test_active_actor_loss_is_the_weighted_mean(self):
        ddpg, aw = robust_aw()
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
        assert out["aw_active"].item() == 1.0 and out["aw_benchmark"].item() == pytest.approx(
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
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), mode="paper_signed", m=1, seed=3)
        aw.on_change()
        aw.benchmark.add_episodes([torch.tensor([0.5])])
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
        aw.benchmark.add_episodes([torch.ones(1)] * 3)
        aw(single_agent_batch())
        assert aw.active
        aw.benchmark.add_episodes([torch.ones(1)])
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

    def test_soft_update_and_params_through_the_wrapper(self):
        """TorchRL code that takes the wrapper for the DDPGLoss it wraps (BenchMARL does):
        SoftUpdate finds the targets, the parameters are the wrapped loss's, and every
        output is a float tensor that can be averaged."""
        ddpg = single_agent_ddpg()
        aw = AdaptiveWeightingLoss(ddpg, m=1)
        updater = SoftUpdate(aw, tau=0.5)
        assert aw.actor_network_params is ddpg.actor_network_params
        assert aw.target_value_network_params is ddpg.target_value_network_params
        assert {id(p) for p in aw.parameters()} == {id(p) for p in ddpg.parameters()}
        assert set(aw.state_dict()) == {f"loss.{k}" for k in ddpg.state_dict()} | {"_extra_state"}
        before = ddpg.target_actor_network_params.clone()
        out = aw(single_agent_batch())
        assert all(out[k].dtype.is_floating_point and out[k].mean().ndim == 0 for k in out.keys())
        (out["loss_actor"] + out["loss_value"]).backward()
        torch.optim.SGD(aw.parameters(), lr=0.1).step()
        updater.step()
        online, target = ddpg.actor_network_params, ddpg.target_actor_network_params
        for key in before.keys(True, True):
            torch.testing.assert_close(target[key], 0.5 * before[key] + 0.5 * online[key].detach())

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

    @pytest.mark.parametrize("case", ["mask", "priority", "mask+priority", "sum", "none"])
    def test_unit_weights_give_the_wrapped_losss_own_actor_loss(self, case, monkeypatch):
        """With every weight 1, AW's actor loss is the wrapped loss's, however that reduces:
        a loss mask, prioritized replay's weights, ``reduction="sum"`` or ``"none"``."""
        ddpg = single_agent_ddpg()
        ddpg.reduction = {"sum": "sum", "none": "none"}.get(case, "mean")
        aw = AdaptiveWeightingLoss(ddpg, m=1)
        aw.on_change()
        aw.benchmark.add_episodes([torch.tensor([0.0])])
        monkeypatch.setattr(
            aw, "_weights", lambda r: (torch.ones_like(r), torch.zeros_like(r, dtype=torch.bool))
        )
        td = single_agent_batch(8)
        if "mask" in case:
            td["collector", "mask"] = torch.tensor([True] * 4 + [False] * 4)
        if "priority" in case:
            td["priority_weight"] = torch.tensor([0.1] * 4 + [1.0] * 4)
        ref, _ = ddpg.loss_actor(td.clone())
        out = aw(td.clone())
        assert out["aw_active"].item() == 1.0
        torch.testing.assert_close(out["loss_actor"], ref, rtol=1e-6, atol=1e-7)

    def test_weights_and_priority_weights_multiply(self):
        """``sum(w * p * l) / sum(p)``: AW's weight on prioritized replay's weighted mean."""
        ddpg, aw = robust_aw()
        td = single_agent_batch()
        td["priority_weight"] = torch.linspace(0.1, 1.0, 32)
        plain = copy.deepcopy(ddpg)
        plain.use_prioritized_weights = False
        plain.reduction = "none"
        per_sample, _ = plain.loss_actor(td.clone())
        w = aw.weights(td["next", "reward"].squeeze(-1))
        p = td["priority_weight"]
        torch.testing.assert_close(
            aw(td.clone())["loss_actor"], (w * p * per_sample).sum() / p.sum()
        )

    @pytest.mark.parametrize("shape", [(4, 1), (4,)])
    @pytest.mark.parametrize("n_agents", [3, 4])  # B != N and B == N
    def test_a_shared_reward_lines_up_with_the_samples_not_the_agents(self, shape, n_agents):
        """Per-agent losses are ``[B, N]``; a reward of ``[B, 1]`` or ``[B]`` is each sample's,
        for all of its agents (not each agent's across samples)."""
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), m=1)
        reward = torch.arange(1.0, 5.0)
        td = TensorDict({"next": {"reward": reward.reshape(shape)}}, [4])
        got = aw._sample_rewards(td, torch.Size([4, n_agents]))
        torch.testing.assert_close(got, reward[:, None].expand(4, n_agents))

    def test_the_reward_read_is_of_the_benchmarks_kind(self):
        """Weighed against a benchmark of the same kind: AW used to build a return-to-go
        benchmark and read the loss's step reward (a typical step got weight ~1.6, not 1)."""
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), m=1)
        assert aw.benchmark.reward == "step" and aw.tensor_keys.reward == "reward"
        group = group_ddpg_loss(make_tag_env("vmas", num_envs=2, seed=0), "agent")
        for kind, leaf in (("step", "reward"), ("return_to_go", "return_to_go")):
            bench = RewardBenchmark(1, reward=kind)
            aw = AdaptiveWeightingLoss(group, benchmark=bench)
            assert aw.tensor_keys.reward == ("agent", leaf)
        teams = TeamRewardBenchmarks({"agent": 1}, m=1, reward="episode_return")
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), benchmark=teams)
        assert aw.tensor_keys.reward == "episode_return"
        td = TensorDict({"next": {"reward": torch.ones(4, 1)}}, [4])
        with pytest.raises(
            KeyError, match=r"no rew_i at \('next', 'episode_return'\).*add_return_keys"
        ):
            aw._sample_rewards(td, torch.Size([4]))

    def test_a_per_agent_reward_stays_per_agent(self):
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), m=1)
        reward = torch.arange(12.0).reshape(4, 3, 1)
        td = TensorDict({"next": {"reward": reward}}, [4])
        torch.testing.assert_close(aw._sample_rewards(td, torch.Size([4, 3])), reward.squeeze(-1))
        with pytest.raises(ValueError, match="does not match the per-sample actor loss"):
            aw._sample_rewards(td, torch.Size([4, 4]))
        # a per-agent reward for a per-sample loss: expand_like's ValueError, told as AW's
        with pytest.raises(ValueError, match=r"set the reward key with set_keys\(reward="):
            aw._sample_rewards(td, torch.Size([4]))

    def test_apply_visits_every_module_once(self):
        """``named_children`` lists the targets for SoftUpdate; ``apply`` (an initialiser, say)
        must still reach each module once, as on the wrapped loss."""
        ddpg = single_agent_ddpg()
        aw = AdaptiveWeightingLoss(ddpg, m=1)
        seen: list[int] = []
        aw.apply(lambda m: seen.append(id(m)))
        assert len(seen) == len(set(seen))
        inner: list[int] = []
        ddpg.apply(lambda m: inner.append(id(m)))
        assert set(inner) <= set(seen) and len(seen) == len(inner) + 1  # + the wrapper
        names = [name for name, _ in aw.named_children()]
        assert "target_actor_network_params" in names  # SoftUpdate still finds them

    def test_never_touches_priority_weight(self):
        ddpg = single_agent_ddpg()
        ddpg.use_prioritized_weights = False
        aw = AdaptiveWeightingLoss(ddpg, m=1)
        aw.on_change()
        aw.benchmark.add_episodes([torch.tensor([0.0])])
        td = single_agent_batch()
        out = aw(td)
        assert "priority_weight" not in td.keys() and "priority_weight" not in out.keys()

    def test_state_dict_round_trip(self):
        aw = AdaptiveWeightingLoss(single_agent_ddpg(), mode="paper_signed", m=2, seed=7)
        aw.on_change()
        aw.benchmark.add_episodes([torch.tensor([1.0]), torch.tensor([3.0])])
        other = AdaptiveWeightingLoss(single_agent_ddpg(seed=1), mode="robust", m=5)
        other.load_state_dict(aw.state_dict())
        assert other.active and other.mode == "paper_signed" and other.benchmark.value == 2.0
        reward = -torch.ones(64)  # all redrawn: the generators must agree
        torch.testing.assert_close(other.weights(reward), aw.weights(reward))
        td = single_agent_batch()
        torch.testing.assert_close(other(td.clone())["loss_value"], aw(td.clone())["loss_value"])

    def test_redraws_use_the_own_generator_on_any_device(self):
        # a reward off the CPU (meta stands in for CUDA here) is redrawn from the loss's own
        # CPU generator: the seed reaches the draws, which a checkpoint's state resumes
        def seeded() -> AdaptiveWeightingLoss:
            aw = AdaptiveWeightingLoss(single_agent_ddpg(), mode="one_plus", m=2, seed=7)
            aw.on_change()
            aw.benchmark.add_episodes([torch.tensor([1.0]), torch.tensor([3.0])])
            return aw

        reward = -torch.ones(64)  # all redrawn
        on_cpu, off_cpu = seeded(), seeded()
        on_cpu.weights(reward)
        w = off_cpu.weights(reward.to("meta"))
        assert w.device.type == "meta" and w.shape == reward.shape
        assert torch.equal(off_cpu._generator.get_state(), on_cpu._generator.get_state())
        assert not torch.equal(off_cpu._generator.get_state(), seeded()._generator.get_state())

    def test_no_seed_draws_from_torchs_generator(self):
        """seed=None seeded every loss with 0: two teams' losses redrew alike, and
        torch.manual_seed did not reach their draws."""
        ddpg = single_agent_ddpg()

        def states(global_seed: int) -> list[torch.Tensor]:
            torch.manual_seed(global_seed)
            return [AdaptiveWeightingLoss(ddpg, m=2)._generator.get_state() for _ in range(2)]

        first, second = states(5)
        assert not torch.equal(first, second)  # one loss after another: their own draws
        assert torch.equal(states(5)[0], first)  # torch.manual_seed sets them
        assert not torch.equal(states(6)[0], first)

    def test_multi_agent_group_with_soft_update(self):
        env = make_tag_env("vmas", num_envs=16, seed=0)
        ddpg = group_ddpg_loss(env, "agent")
        updater = SoftUpdate(ddpg, tau=0.5)
        aw = AdaptiveWeightingLoss(
            ddpg, m=16, benchmark=TeamRewardBenchmarks({"agent": 3}, m=16, reward="step")
        )
        assert aw.tensor_keys.reward == ("agent", "reward")  # follows the wrapped loss
        batch = env.rollout(25).reshape(-1)
        aw.on_change()
        assert aw.benchmark.update(batch.reshape(16, 25))
        target_before = ddpg.target_value_network_params.clone()
        opt = torch.optim.Adam(aw.parameters(), lr=1e-2)
        for _ in range(3):
            out = aw(batch[:64].clone())
            (out["loss_actor"] + out["loss_value"]).backward()
            opt.step()
            opt.zero_grad()
            updater.step()
        assert out["aw_active"].item() == 1.0 and out["weight_abs_mean"].item() > 0
        assert {"weight_q05_agent", "weight_q95_agent", "weight_low_frac_agent"} <= set(out.keys())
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
    def test_out_keys_are_what_forward_writes_and_select_like_ddpgs(self):
        """The wrapped loss's metadata and the per-team statistics were missing: selecting
        the two losses kept DDPG's metadata, and selecting ``pred_value`` raised."""
        ddpg, aw = robust_aw()
        td = single_agent_batch()
        out = aw(td.clone())
        assert set(ddpg.out_keys) <= set(aw.out_keys)
        assert set(aw.out_keys) <= set(out.keys())

        def selected(loss):
            assert loss.select_out_keys("loss_actor", "pred_value") is loss
            try:
                return set(loss(td.clone()).keys())
            except RuntimeError:  # an older tensordict (0.11) fails DDPGLoss's own selection here
                return RuntimeError

        plain, wrapped = selected(single_agent_ddpg()), selected(aw)
        assert wrapped == plain  # as the wrapped loss does, whatever it does
        if plain is not RuntimeError:
            assert {"loss_actor", "pred_value"} <= wrapped
            assert not {"loss_value", "target_value", "weight_mean", "aw_active"} & wrapped
        teams = TeamRewardBenchmarks({"a": 1, "b": 1}, m=2, reward="step")
        per_team = AdaptiveWeightingLoss(single_agent_ddpg(), benchmark=teams)
        assert {"weight_q05_a", "weight_high_frac_b"} <= set(per_team.out_keys)

    def test_loss_actor_and_loss_value_are_the_forwards(self):
        """TorchRL code calls ``loss.loss_actor(td)`` / ``loss.loss_value(td)`` on a
        DDPGLoss: on the wrapper they were an AttributeError."""
        ddpg, aw = robust_aw()
        td = single_agent_batch()
        out = aw(td.clone())
        actor, _ = aw.loss_actor(td.clone())
        value, _ = aw.loss_value(td.clone())
        assert actor == out["loss_actor"] and value == out["loss_value"]
        assert actor != ddpg.loss_actor(td.clone())[0]  # weighted: not the plain one
        aw.deactivate()
        assert aw.loss_actor(td.clone())[0] == ddpg.loss_actor(td.clone())[0]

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
            ({"mode": "paper"}, ValueError, "use 'paper_signed'"),
            ({"m": 0}, ValueError, "m must be an int >= 1"),
            ({"max_duration": 0}, ValueError, "max_duration must be an int >= 1"),
            ({"benchmark": 5}, TypeError, "benchmark must be a RewardBenchmark"),
            ({"stop_criterion": 3}, TypeError, "stop_criterion must be callable"),
            ({"eps": 0}, ValueError, "eps must be a number > 0"),
            ({"seed": "a"}, ValueError, "seed must be an int or None, got 'a'"),  # int()'s error
            ({"seed": 1.5}, ValueError, "seed must be an int or None"),  # int() took it silently
        ],
    )
    def test_options(self, kw, exc, words):
        with pytest.raises(exc, match=words):
            AdaptiveWeightingLoss(single_agent_ddpg(), **kw)

    def test_numpy_integers_are_taken_as_the_sampler_takes_them(self):
        aw = AdaptiveWeightingLoss(
            single_agent_ddpg(), m=np.int64(3), max_duration=np.int32(7), seed=np.int64(2)
        )
        assert (aw.benchmark.m, aw.max_duration) == (3, 7)
        assert type(aw.benchmark.m) is int and type(aw.max_duration) is int


# ------------------------------------------------- the wrapper as a drop-in, in TorchRL code
def test_a_saved_aw_loss_loads_into_a_fresh_one():
    """TorchRL builds a loss's value estimator on its first forward: a fresh wrapper had no
    place for ``loss._value_estimator.*`` (a bare DDPGLoss loads it)."""
    batch = single_agent_batch()
    aw = AdaptiveWeightingLoss(single_agent_ddpg(), m=2)
    aw(batch)
    fresh = AdaptiveWeightingLoss(single_agent_ddpg(seed=1), m=2)
    fresh.load_state_dict(aw.state_dict())
    a, b = aw(batch.clone()), fresh(batch.clone())
    for key in ("loss_actor", "loss_value"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_value_estimator_calls_reach_the_wrapped_loss():
    from torchrl.objectives import ValueEstimators

    ddpg = single_agent_ddpg()
    aw = AdaptiveWeightingLoss(ddpg)
    assert aw.make_value_estimator(ValueEstimators.TD0, gamma=0.5) is aw  # raised before
    assert aw.value_estimator is ddpg.value_estimator
    assert float(ddpg.value_estimator.gamma) == 0.5


def test_reset_parameters_recursive_resets_the_wrapped_networks():
    ddpg = single_agent_ddpg()
    aw = AdaptiveWeightingLoss(ddpg)
    before = [p.detach().clone() for p in ddpg.actor_network_params.values(True, True)]
    aw.reset_parameters_recursive()  # did nothing before
    after = list(ddpg.actor_network_params.values(True, True))
    assert any(not torch.equal(b, a) for b, a in zip(before, after, strict=True))


def test_maddpg_imports_after_an_aw_loss_was_built():
    """tensordict turns a class's out_keys list into a property at the first instance:
    ``LOG_KEYS = tuple(AdaptiveWeightingLoss.out_keys)`` then raised a TypeError."""
    import subprocess
    import sys

    code = (
        "import torch\n"
        "from torchrl.modules import Actor, ValueOperator\n"
        "from torchrl.objectives import DDPGLoss\n"
        "from ace_torchrl.objectives import AdaptiveWeightingLoss\n"
        "class Q(torch.nn.Module):\n"
        "    def __init__(self):\n"
        "        super().__init__()\n"
        "        self.net = torch.nn.Linear(5, 1)\n"
        "    def forward(self, obs, act):\n"
        "        return self.net(torch.cat([obs, act], -1))\n"
        "q = ValueOperator(Q(), in_keys=['observation', 'action'])\n"
        "AdaptiveWeightingLoss(DDPGLoss(Actor(torch.nn.Linear(3, 2)), q))\n"
        "from ace_torchrl.experiments.maddpg import LOG_KEYS\n"
        "print(LOG_KEYS[:2])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "('loss_actor', 'loss_value')"
