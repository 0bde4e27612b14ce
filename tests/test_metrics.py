"""The paper's metrics on synthetic curves with known answers, and the change detector."""

from __future__ import annotations

import numpy as np
import pytest

from ace_torchrl.metrics import (
    OnlineSteadyState,
    PageHinkley,
    efficiency_growth_rate,
    local_optimum_degree,
    match_detections,
    reward_growth_rate,
    smooth,
    steady_state,
    trapped,
)

EP = np.arange(500, 30_001, 500)  # a 30,000-episode run logged every 500 episodes


def settling(level_before=20.0, level_after=30.0, tau=2000.0, change=10_000, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    y = np.where(
        change >= EP,
        level_before,
        level_after - (level_after - level_before) * np.exp(-(EP - change) / tau),
    )
    return y + noise * rng.standard_normal(len(EP))


class TestSteadyState:
    def test_known_start_and_stable_reward(self):
        s = steady_state(EP, settling(), change=10_000)
        # band = 10% of max(|30|, span 10) = 3: 10 exp(-t/2000) < 3 from t = 2408, the point
        # at 12,500
        assert s.settled and s.start == 12_500 and s.k == 2_500 and not s.censored
        assert s.stable_reward == pytest.approx(settling()[EP >= 12_500].mean())
        assert s.final_level == pytest.approx(settling()[EP > 25_000].mean())

    def test_a_curve_that_settles_at_90_percent_gets_k_at_90_percent(self):
        """No ceiling: a start inside the segment's last quarter is measured as it is."""
        y = np.where(EP <= 28_000, 5.0 + 0.5 * (EP % 1000 == 0), 30.0)  # jumps at 90%
        s = steady_state(EP, y, change=10_000)
        assert s.settled and s.k == 18_500  # 28,500 is the first point of the new level
        assert s.k / (30_000 - 10_000) == pytest.approx(0.925)
        y = np.where(EP <= 28_000, 5.0, 30.0)
        assert steady_state(EP, y, change=10_000).k == 18_500

    def test_a_slower_method_settles_later(self):
        fast = steady_state(EP, settling(tau=1000), change=10_000)
        slow = steady_state(EP, settling(tau=4000), change=10_000)
        assert fast.k < slow.k

    def test_noise_widens_the_band_but_keeps_a_start(self):
        s = steady_state(EP, settling(noise=0.5), change=10_000)
        assert s.settled and 10_000 < s.start <= 20_000

    def test_unsettled_segments_are_censored_at_their_length(self):
        ramp = np.linspace(0, 60, len(EP))
        s = steady_state(EP, ramp, change=10_000)
        assert s.reason == "trend" and s.censored and s.k == 20_000 and s.start is None
        assert s.stable_reward is None and s.final_level is not None
        late = np.where(EP < 29_500, 5.0, 40.0)  # still moving at its last point
        assert steady_state(EP, late, change=10_000).censored
        # too few points to judge: still counted (censored, with its final level), not
        # dropped from the statistics as before
        short = steady_state(EP[:5], settling()[:5], change=0)
        assert short.reason == "short" and short.censored and short.k == EP[4]
        assert short.final_level == pytest.approx(settling()[3:5].mean())
        empty = steady_state(EP, settling(), change=EP[-1], end=EP[-1] + 500)
        assert empty.censored and empty.k == 500 and empty.final_level is None

    def test_white_noise_around_a_level_is_settled_from_the_start(self):
        """A stationary curve is at its level throughout: k is its first point, not the
        chance last excursion of its noise."""
        ks = [
            steady_state(
                EP, 20.0 + 5.0 * np.random.default_rng(seed).standard_normal(len(EP)), change=10_000
            ).k
            for seed in range(40)
        ]
        assert sum(k is not None and k <= 1000 for k in ks) >= 34, ks

    def test_a_flat_segment_is_settled_from_its_first_point(self):
        s = steady_state(EP, np.full(len(EP), 5.0), change=10_000)
        assert s.settled and s.k == 500 and s.reason == "settled from the first point"

    def test_a_non_finite_point_censors_the_segment_where_it_is(self):
        """A curve that turns NaN (or inf) was never seen to the segment's end: censored at its
        first non-finite point, with no level, not settled on the points before it."""
        flat = np.full(len(EP), 5.0)
        for bad, at in ((np.nan, 18_000), (np.inf, 30_000), (-np.inf, 10_500)):
            y = flat.copy()
            y[at <= EP] = bad
            s = steady_state(EP, y, change=10_000)
            assert not s.settled and s.censored and s.reason == "non-finite", (bad, at, s)
            assert s.k == at - 10_000 and s.final_level is None and s.stable_reward is None
        # before the change it does not matter: the segment is finite
        y = flat.copy()
        y[EP == 5000] = np.nan
        assert steady_state(EP, y, change=10_000).settled

    def test_the_noise_gate_is_inert_at_its_default_and_bites_below_it(self):
        """The reference stretch lies inside the segment, so its standard deviation is at most
        half the segment's range (Popoviciu), and the scale is at least that range: "noisy"
        cannot happen at max_noise=0.5, as the docs say. Below 0.5 it can."""
        rng = np.random.default_rng(0)
        reasons, low = set(), set()
        for _ in range(300):
            y = rng.standard_normal(len(EP)) * rng.choice([0.1, 5.0, 20.0])
            y[EP > 25_000] += 20.0 * rng.standard_normal((EP > 25_000).sum())  # a wild tail
            reasons.add(steady_state(EP, y, change=10_000).reason)
            low.add(steady_state(EP, y, change=10_000, max_noise=0.2).reason)
        assert "noisy" not in reasons and "noisy" in low, (reasons, low)

    def test_an_empty_curve_is_an_empty_segment(self):
        s = steady_state([], [], change=10_000)
        assert s.k == 0 and s.end == 10_000 and s.censored and s.final_level is None

    def test_levels_near_zero_use_the_curve_span(self):
        y = settling(level_before=-10.0, level_after=0.0)  # shaped returns can settle near 0
        s = steady_state(EP, y, change=10_000)
        seg = y[EP > 10_000]
        assert s.settled and s.band == pytest.approx(0.1 * (seg.max() - seg.min()))

    def test_segment_ends_at_the_next_change(self):
        y = settling()
        y[EP > 20_000] = 100.0  # a later phase must not leak into this segment
        s = steady_state(EP, y, change=10_000, end=20_000)
        assert s.settled and s.end == 20_000 and s.stable_reward < 31

    def test_bad_parameters(self):
        with pytest.raises(ValueError, match="ref and final_fraction must be in"):
            steady_state(EP, settling(), change=0, ref=1.5)
        with pytest.raises(ValueError, match="window must be"):
            steady_state(EP, settling(), change=0, window=0)
        with pytest.raises(ValueError, match="same length"):
            steady_state(EP, settling()[:-1], change=0)
        with pytest.raises(ValueError, match="min_points must be >= 1 point, got 0"):
            steady_state([], [], change=0, min_points=0)  # a NumPy error on no points before

    def test_smooth_is_trailing(self):
        assert smooth([1, 3, 5, 7], 3).tolist() == [1.0, 2.0, 3.0, 5.0]


class TestDerived:
    def test_sigma_trapped_and_growth_rates(self):
        assert local_optimum_degree(23.64, 31.28) == pytest.approx(-0.244, abs=1e-3)
        assert trapped(-0.244) is True and trapped(-0.055) is False and trapped(None) is None
        assert reward_growth_rate(29.56, 23.64) == pytest.approx(0.25, abs=1e-3)
        assert efficiency_growth_rate(6, 7) == pytest.approx(0.143, abs=1e-3)
        assert local_optimum_degree(None, 3.0) is None and efficiency_growth_rate(5, None) is None


class TestOnline:
    def test_agrees_with_the_offline_detector(self):
        y = settling(noise=0.3)
        online = OnlineSteadyState(window=1500)
        online.reset(10_000)
        converged_at = next(
            e for e, v in zip(EP, y, strict=True) if e > 10_000 and online.update(e, v)
        )
        offline = steady_state(EP, y, change=10_000)
        assert offline.reached and converged_at >= offline.start

    @pytest.mark.parametrize("level", [0.0, 30.0])
    def test_levels_near_zero_settle_online_as_offline(self, level):
        """The online rule scales its band by the curve's span since the change, as the
        offline one does: a return settling at 0 switches AW off (it did by chance before)."""
        ep = np.arange(10_500, 30_001, 500).astype(float)
        online_settled = offline_settled = 0
        for seed in range(12):
            noise = 0.3 * np.random.default_rng(seed).standard_normal(len(ep))
            y = level - 10.0 * np.exp(-(ep - 10_000) / 1500) + noise
            offline_settled += steady_state(ep, y, change=10_000, window=3).settled
            online = OnlineSteadyState()
            online.reset(10_000)
            online_settled += any([online.update(e, v) for e, v in zip(ep, y, strict=True)])
        assert offline_settled == 12 and online_settled == 12, (offline_settled, online_settled)

    def test_never_converges_on_a_ramp(self):
        online = OnlineSteadyState()
        online.reset(0)
        assert not any(
            online.update(e, v) for e, v in zip(EP, np.linspace(0, 60, len(EP)), strict=True)
        )

    def test_state_round_trip(self):
        a = OnlineSteadyState()
        for e, v in zip(EP[:10], settling()[:10], strict=True):
            a.update(e, v)
        b = OnlineSteadyState()
        b.load_state_dict(a.state_dict())
        assert b.state_dict() == a.state_dict()


class TestPageHinkley:
    def test_detects_a_jump_quickly_and_not_slow_drift(self):
        rng = np.random.default_rng(0)
        drift = np.linspace(10, 20, 40) + rng.standard_normal(40)
        jump = np.concatenate([drift, drift[-1] - 8 + rng.standard_normal(20)])
        ph = PageHinkley()
        alarms = [i for i, x in enumerate(jump) if ph.update(x)]
        assert alarms and 40 <= alarms[0] <= 43  # within a few batches of the jump
        ph = PageHinkley()
        assert not [i for i, x in enumerate(drift) if ph.update(x)]

    def test_matching(self):
        m = match_detections([3_000, 10_500, 12_000, 41_000], [10_000, 35_000], max_delay=5_000)
        assert m == {"delays": [500], "missed": 1, "false_alarms": 3}
        # two alarms at one episode: the second is a false one (it was counted as matched)
        m = match_detections([10_500, 10_500, 41_000], [10_000, 35_000], max_delay=5_000)
        assert m == {"delays": [500], "missed": 1, "false_alarms": 2}
        # an alarm after the second change is its detection, not the first one's (late)
        m = match_detections([12_500], [10_000, 12_000], max_delay=5_000)
        assert m == {"delays": [500], "missed": 1, "false_alarms": 0}

    def test_bad_parameters(self):
        with pytest.raises(ValueError, match="window must be >= 3"):
            PageHinkley(window=2)


def test_rliable_intervals_do_not_depend_on_numpys_global_generator():
    """rliable 1.2 ignores its random_state (np.random.choice): the intervals must still be
    the same whatever the caller's global state, and that state is left as it was."""
    from ace_torchrl.metrics.aggregate import iqm, probability_of_improvement

    x, y = [3.0, 4.1, 5.2, 2.2, 6.0], [1.0, 2.5, 3.5, 4.4, 2.0]
    results = []
    for seed in (1, 2):
        np.random.seed(seed)
        results.append((iqm(x), probability_of_improvement(x, y)))
        assert np.random.get_state()[1][:4].tolist() == (
            np.random.RandomState(seed).get_state()[1][:4].tolist()
        )
    assert results[0] == results[1]


def test_steady_state_refuses_points_out_of_order_and_an_end_before_the_change():
    """k and the windows come from the points' order: shuffled, the same curve gave k=3500
    for 2500; duplicated points moved the level."""
    ep = np.arange(500, 30_001, 500)
    curve = np.where(ep <= 10_000, 20.0, 30.0 - 10.0 * np.exp(-(ep - 10_000) / 2000))
    order = np.random.default_rng(0).permutation(len(ep))
    with pytest.raises(ValueError, match="episodes must be strictly increasing"):
        steady_state(ep[order], curve[order], change=10_000)
    twice = np.repeat(np.arange(len(ep)), 2)
    with pytest.raises(ValueError, match="episodes must be strictly increasing"):
        steady_state(ep[twice], curve[twice], change=10_000)
    with pytest.raises(ValueError, match=r"end \(10000\) must not come before change \(20000\)"):
        steady_state(ep, curve, change=20_000, end=10_000)
    assert steady_state(ep, curve, change=10_000).k == 2500  # in order, as before


def test_a_figures_band_is_the_means_t_interval_on_its_seeds():
    """Labelled 95% over seeds: 1.96 standard errors is 30% short of it on 5 seeds."""
    from scipy import stats

    from ace_torchrl.experiments.report import figures

    class Axes:
        def plot(self, *args, **kwargs):
            pass

        def fill_between(self, x, low, high, **kwargs):
            self.band = (np.asarray(low), np.asarray(high))

    ys = np.random.default_rng(1).normal(size=(5, 7))
    ax = Axes()
    figures._band(ax, np.arange(7), ys, "C0", "ma-d")
    low, high = ax.band
    ci = stats.t.interval(0.95, 4, loc=ys.mean(0), scale=stats.sem(ys, axis=0))
    np.testing.assert_allclose(low, ci[0])
    np.testing.assert_allclose(high, ci[1])
