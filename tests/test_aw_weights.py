"""Adaptive Weighting's formulas: each mode on sparse, negative and shaped rewards."""

from __future__ import annotations

import pytest
import torch

from ace_torchrl.envs import make_tag_env
from ace_torchrl.objectives import (
    AW_MODES,
    BenchmarkStats,
    adaptive_weights,
    weight_summary,
)


def stats(values) -> BenchmarkStats:
    return BenchmarkStats.of(torch.as_tensor(values, dtype=torch.float32))


def weights(reward, bench: BenchmarkStats, mode: str, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return adaptive_weights(torch.as_tensor(reward), bench, mode, generator=gen)[0]


def sparse_hunters(n: int = 10_000, p: float = 0.05, seed: int = 0) -> torch.Tensor:
    """Unshaped hunter step rewards: 0, or +10 on a capture (5% of steps)."""
    g = torch.Generator().manual_seed(seed)
    return 10.0 * (torch.rand(n, generator=g) < p).float()


class TestLiteralModes:
    def test_paper_signed_inside_range(self):
        w, redrawn = adaptive_weights(
            torch.tensor([3.0, 1.0, 0.5]), BenchmarkStats(1.0, 1.0, 1.0), "paper_signed"
        )
        torch.testing.assert_close(w, torch.tensor([0.5, 0.0, -1 / 3]))
        assert not redrawn.any()

    def test_paper_signed_redraws_out_of_range(self):
        # (r - m)/(r + m) with m = 1: r = -3 -> 2 (> 1), r = -0.5 -> -3 (< -1)
        reward = torch.tensor([-3.0] * 500 + [-0.5] * 500)
        gen = torch.Generator().manual_seed(0)
        w, redrawn = adaptive_weights(
            reward, BenchmarkStats(1.0, 1.0, 1.0), "paper_signed", generator=gen
        )
        assert redrawn.all()
        assert ((w[:500] > 0) & (w[:500] < 1)).all() and ((w[500:] < 0) & (w[500:] > -1)).all()
        assert abs(w[:500].mean().item() - 0.5) < 0.05  # U(0, 1)

    def test_zero_or_non_finite_denominator_by_sign(self):
        bench = BenchmarkStats(2.0, 2.0, 1.0)
        w, redrawn = adaptive_weights(torch.tensor([-2.0, 2.0]), bench, "paper_signed")
        assert -1 < w[0] < 0 and redrawn[0]  # r + m = 0, d = -4 < 0
        assert w[1] == 0 and not redrawn[1]
        w0, r0 = adaptive_weights(
            torch.tensor([0.0]), BenchmarkStats(0.0, 0.0, 1.0), "paper_signed"
        )
        assert w0.item() == 0 and not r0.any()  # 0/0, d = 0

    def test_one_plus_is_one_more_than_paper_signed(self):
        reward = torch.linspace(-3, 3, 61)
        bench = BenchmarkStats(1.5, 1.5, 1.0)
        torch.testing.assert_close(
            weights(reward, bench, "one_plus", 5), 1 + weights(reward, bench, "paper_signed", 5)
        )

    def test_literal_modes_collapse_on_sparse_hunters(self):
        """What DESIGN.md 2.2 measured: ~95% of sparse hunter steps sit below the mean."""
        reward = sparse_hunters()
        bench = stats(reward)
        below = reward < bench.mean
        assert below.float().mean() > 0.9
        assert (weights(reward, bench, "one_plus")[below] == 0).all()  # switched off
        assert (weights(reward, bench, "paper_signed")[below] == -1).all()  # reversed

    def test_one_plus_is_inverted_for_negative_rewards(self):
        """A caught prey step (-10) gets the *highest* one_plus weight: the inversion."""
        reward = torch.tensor([0.0] * 95 + [-10.0] * 5)
        w = weights(reward, stats(reward), "one_plus")
        assert w[-1] > w[0]


class TestRobust:
    def test_monotone_never_negative_one_at_the_benchmark(self):
        bench = BenchmarkStats(mean=3.0, median=1.0, scale=2.0)
        reward = torch.linspace(-50, 50, 201)
        w = weights(reward, bench, "robust")
        assert (w >= 0).all() and (w <= 2).all()
        assert (w.diff() >= 0).all()
        assert weights(torch.tensor([1.0]), bench, "robust").item() == 1.0

    def test_sparse_hunters_captures_weighted_up(self):
        reward = sparse_hunters()
        w = weights(reward, stats(reward), "robust")
        assert (w[reward == 0] == 1).all()  # the median step: plain DDPG
        assert (w[reward == 10] > 1.9).all()  # a capture: weighted up

    def test_negative_prey_caught_steps_weighted_down(self):
        reward = torch.tensor([0.0] * 95 + [-10.0] * 5)
        w = weights(reward, stats(reward), "robust")
        assert (w[:95] == 1).all() and (w[95:] < 0.1).all()

    def test_shaped_mixed_sign_rewards(self):
        """Shaped simple_tag rewards (both signs, random policies): sign-correct for both
        teams, no weight reversed, the median sample at 1."""
        env = make_tag_env(
            "vmas", num_envs=64, seed=0, shape_adversary_rew=True, shape_agent_rew=True
        )
        batch = env.rollout(25)
        for group in ("adversary", "agent"):
            reward = batch["next", group, "reward"].reshape(-1)
            assert (
                (reward < 0).any() and (reward > 0).any()
                if group == "agent"
                else (reward < 0).any()
            )
            bench = stats(reward)
            w = weights(reward, bench, "robust")
            assert (w >= 0).all()
            above, below = reward > bench.median, reward < bench.median
            assert (w[above] > 1).all() and (w[below] < 1).all()
            summary = weight_summary(w, "robust")
            assert summary["q05"] < 1 < summary["q95"]
            # near-symmetric around 1: the weighted loss keeps DDPG's scale
            assert abs(w.mean().item() - 1) < 0.2

    def test_non_finite_reward_gets_unit_weight(self):
        bench = BenchmarkStats(0.0, 0.0, 1.0)
        for mode in AW_MODES:
            w, redrawn = adaptive_weights(torch.tensor([float("nan")]), bench, mode)
            assert w.item() == 1.0 and not redrawn.any()


def test_benchmark_stats_fall_back_to_std_when_mad_is_zero():
    s = stats(sparse_hunters())
    assert s.median == 0.0 and s.scale == pytest.approx(
        float(sparse_hunters().std(unbiased=False)), rel=1e-5
    )
    with pytest.raises(ValueError, match="at least one finite value"):
        stats([float("nan")])


def test_weight_summary_bounds():
    out = weight_summary(torch.tensor([-1.0, -0.995, 0.0, 1.0]), "paper_signed")
    assert out["low_frac"].item() == 0.5 and out["high_frac"].item() == 0.25


def test_weight_summary_under_a_float64_default_dtype():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:  # quantile() refused its float64 q against the float32 weights
        out = weight_summary(torch.tensor([0.0, 1.0, 1.0, 2.0]), "robust")
    finally:
        torch.set_default_dtype(previous)
    assert out["q50"].item() == 1.0


@pytest.mark.parametrize(("mode", "hint"), [("paper", "paper_signed"), ("normalized", "robust")])
def test_renamed_modes_say_so(mode, hint):
    with pytest.raises(ValueError, match=f"mode must be one of .*use '{hint}'"):
        adaptive_weights(torch.zeros(2), BenchmarkStats(0.0, 0.0, 1.0), mode)
