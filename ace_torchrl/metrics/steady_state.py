"""The paper's metrics (Table 2, eq. 16) as pure functions on reward curves.

A *curve* is a pair of arrays: the episode count at each point (increasing) and the team
return at that point (``metrics.csv``'s ``episodes`` and ``hunters_return``). A *segment* is
the part of a curve between a change and the next change (or the end).

Steady state (DESIGN.md section 4): on the (optionally smoothed) segment, the first point
from which the curve stays inside a band around its final reference level until the segment
ends. The reference level is the mean of the segment's last ``ref`` fraction (at least
``min_ref`` points); the band's half-width is ``max(tolerance * max(|level|, span),
noise * sd)``, ``span`` the segment's range and ``sd`` the curve's
point-to-point noise (from the MAD of its first differences, blind to a smooth transient),
so the band scales with the curve's own excursion even where the level is near 0 (shaped returns), and a noisy end widens it.
The start may lie anywhere in the segment: there is no ceiling. A segment that never leaves
the band is settled from its first point. A segment that does not settle (its reference
stretch still trends by more than the band, its settled stretch drifts by more than the band,
or its last point lies outside the band) is **right-censored**: ``k`` is the segment's length
and ``settled`` is False, so that survival estimates (:func:`ace_torchrl.metrics.kaplan_meier`)
count it, never drop it. A reference stretch whose standard deviation exceeds ``max_noise`` of
the scale is censored too (``reason="noisy"``), but at the default ``max_noise=0.5`` this never
happens: the stretch lies inside the segment, whose range is at most the scale, and a set of
values within a range of ``span`` has a standard deviation of at most ``span / 2``
(Popoviciu's inequality). Only a ``max_noise`` below 0.5 makes the gate bite.

A segment holding a non-finite point (a diverged curve) was never seen to its end: it is
censored at its first such point (``reason="non-finite"``) with no final level.

Final level: the mean of the segment's last quarter (``final_fraction``), defined for every
finite segment, settled or not. Stable reward ``R``: the mean from the steady-state start to the
segment end (settled segments only). Number of training ``k``: episodes from the change to
the steady-state start (the segment's length when censored).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "DEFAULTS",
    "OnlineSteadyState",
    "SteadyState",
    "efficiency_growth_rate",
    "local_optimum_degree",
    "reward_growth_rate",
    "smooth",
    "steady_state",
    "trapped",
]

#: Defaults, in the curve's own units (episodes); see :func:`steady_state`. They suit the
#: evaluation curve (one point every 500 episodes): no smoothing, the last 10% of the
#: segment as the reference. ``OnlineSteadyState`` (AW's switch-off, on training returns)
#: keeps its own smoothing window.
DEFAULTS = {
    "window": 1,
    "ref": 0.1,
    "min_ref": 4,
    "final_fraction": 0.25,
    "tolerance": 0.1,
    "noise": 3.0,
    "max_noise": 0.5,
    "min_points": 8,
}
ONLINE_WINDOW = 1500


def smooth(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing moving average over ``window`` points (the first points average what exists).

    Trailing, so that the online detector (which only sees the past) and the offline one
    agree on every prefix.

    Examples:
        >>> smooth([0, 2, 4, 6], 2).tolist()
        [0.0, 1.0, 3.0, 5.0]
    """
    x = np.asarray(values, dtype=float)
    if window < 1:
        raise ValueError(f"window must be >= 1 point, got {window}")
    c = np.cumsum(np.insert(x, 0, 0.0))
    n = np.arange(1, len(x) + 1)
    lo = np.maximum(0, n - window)
    return (c[n] - c[lo]) / (n - lo)


@dataclass(frozen=True)
class SteadyState:
    """Where a segment settles.

    ``start`` is the steady-state start (``None`` when censored, a too short segment
    included), ``k`` the episodes from the change to it (the segment's length when censored),
    ``settled`` whether the event was observed, ``final_level`` the mean of the segment's
    last quarter.

    Examples:
        >>> import numpy as np
        >>> ep = np.arange(500, 30_001, 500)
        >>> flat = steady_state(ep, np.full(len(ep), 5.0), change=10_000)
        >>> flat.settled, flat.k, flat.censored
        (True, 500, False)
        >>> ramp = steady_state(ep, ep / 1000.0, change=10_000)
        >>> ramp.settled, ramp.k, ramp.censored, ramp.to_dict()["reason"]
        (False, 20000, True, 'trend')
    """

    change: int
    end: int
    start: int | None
    stable_reward: float | None
    k: int | None
    level: float | None
    band: float | None
    final_level: float | None = None
    settled: bool = False
    reason: str = ""

    @property
    def reached(self) -> bool:
        return self.settled

    @property
    def censored(self) -> bool:
        return self.k is not None and not self.settled

    def to_dict(self) -> dict:
        return asdict(self)


def _points(episodes: np.ndarray, span_episodes: int) -> int:
    if len(episodes) < 2:
        return 1
    step = float(np.median(np.diff(episodes)))
    return max(1, round(span_episodes / max(step, 1e-9)))


def steady_state(
    episodes: Sequence[float],
    values: Sequence[float],
    *,
    change: int,
    end: int | None = None,
    window: int = DEFAULTS["window"],
    ref: float = DEFAULTS["ref"],
    min_ref: int = DEFAULTS["min_ref"],
    final_fraction: float = DEFAULTS["final_fraction"],
    tolerance: float = DEFAULTS["tolerance"],
    noise: float = DEFAULTS["noise"],
    max_noise: float = DEFAULTS["max_noise"],
    min_points: int = DEFAULTS["min_points"],
) -> SteadyState:
    """The steady state of the segment ``(change, end]`` of a curve; see the module docstring.

    Args:
        episodes, values: the curve.
        change: the episode of the change that starts the segment (0 for the first phase).
        end: the last episode of the segment (default: the curve's end).
        window: trailing smoothing window, in points (1: none).
        ref: fraction of the segment whose mean is the reference level (>= ``min_ref`` points).
        final_fraction: fraction of the segment whose mean is the final level.
        tolerance: band half-width relative to ``max(|level|, span)``.
        noise: band half-width in standard deviations of the curve's noise.
        max_noise: a reference stretch whose standard deviation exceeds ``max_noise`` of the
            scale: censored (``reason="noisy"``). Inert at 0.5 or above, the default: that
            standard deviation is at most half the segment's range (see the module docstring).
        min_points: fewer points in the segment: ``reason="short"``, censored (``k`` the
            segment's length, not settled) with the final level of the points it has, so
            that the seed still counts in every statistic.

    Examples:
        >>> import numpy as np
        >>> ep = np.arange(500, 30_001, 500)
        >>> curve = np.where(ep <= 10_000, 20.0, 30.0 - 10.0 * np.exp(-(ep - 10_000) / 2000))
        >>> s = steady_state(ep, curve, change=10_000)
        >>> s.settled, s.k, round(s.stable_reward, 1)
        (True, 2500, 29.6)
        >>> ramp = steady_state(ep, ep / 1000.0, change=10_000)
        >>> ramp.settled, ramp.k, ramp.reason
        (False, 20000, 'trend')
    """
    if not 0 < ref < 1 or not 0 < final_fraction <= 1:
        raise ValueError(f"ref and final_fraction must be in (0, 1), got {ref}, {final_fraction}")
    if tolerance < 0 or noise < 0:
        raise ValueError("tolerance and noise must be >= 0")
    if window < 1:
        raise ValueError(f"window must be >= 1 point, got {window}")
    if min_points < 1:  # an empty segment would then be judged (and fail on no points)
        raise ValueError(f"min_points must be >= 1 point, got {min_points}")
    ep = np.asarray(episodes, dtype=float)
    y = np.asarray(values, dtype=float)
    if ep.shape != y.shape:
        raise ValueError(
            f"episodes and values must have the same length, got {ep.shape} and {y.shape}"
        )
    if np.any(np.diff(ep) <= 0):  # k and the windows are read from the points' order
        raise ValueError("episodes must be strictly increasing (sorted, each point once)")
    if end is None:  # the curve's end (an empty curve: an empty segment)
        end = max(int(ep.max()), change) if len(ep) else change
    end = int(end)
    if end < change:
        raise ValueError(f"end ({end}) must not come before change ({change})")
    keep = (ep > change) & (ep <= end)
    ep, y = ep[keep], y[keep]
    length = end - change
    bad = ~np.isfinite(y)
    if bad.any():  # seen only up to its first non-finite point: censored there, with no level
        k = int(ep[bad][0]) - change
        return SteadyState(change, end, None, None, k, None, None, None, False, "non-finite")
    final_level = float(y[-max(1, math.ceil(final_fraction * len(y))) :].mean()) if len(y) else None
    if len(ep) < min_points:  # too few points to judge: counted, as never seen to settle
        return SteadyState(change, end, None, None, length, None, None, final_level, False, "short")
    s = smooth(y, window)
    n_ref = min(len(s), max(min_ref, math.ceil(ref * len(s))))
    span = float(s.max() - s.min())
    level, band, problem = _settled(
        ep[-n_ref:], s[-n_ref:], tolerance, noise, max_noise, span, _jitter(s)
    )

    def censored(reason: str) -> SteadyState:
        return SteadyState(change, end, None, None, length, level, band, final_level, False, reason)

    if problem:
        return censored(problem)
    outside = np.abs(s - level) > band
    if outside[-1]:
        return censored("ends outside the band")
    first = int(np.nonzero(outside)[0][-1]) + 1 if outside.any() else 0
    if len(s) - first >= 3:  # the settled stretch itself must not drift out of its band
        slope = np.polyfit(ep[first:], s[first:], 1)[0]
        if abs(slope) * (ep[-1] - ep[first]) > band:
            return censored("trend")
    start = int(ep[first])
    return SteadyState(
        change,
        end,
        start,
        float(y[first:].mean()),
        start - change,
        level,
        band,
        final_level,
        True,
        "" if outside.any() else "settled from the first point",
    )


def _jitter(s: np.ndarray) -> float:
    """A curve's point-to-point noise, robust to a smooth transient: the MAD of its first
    differences (for white noise of std sd, 1.4826 MAD(diff) / sqrt(2) estimates sd)."""
    d = np.diff(s)
    return 1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2) if len(d) else 0.0


def _settled(
    ep: np.ndarray,
    tail_s: np.ndarray,
    tolerance: float,
    noise: float,
    max_noise: float,
    span: float = 0.0,
    jitter: float | None = None,
) -> tuple[float, float, str]:
    """Level and band of a smoothed stretch, and why it is not settled ("" if it is)."""
    level = float(tail_s.mean())
    spread = float(tail_s.std())
    scale = max(abs(level), span)
    band = max(tolerance * scale, noise * (spread if jitter is None else jitter))
    if spread > max_noise * scale:
        return level, band, "noisy"
    slope = np.polyfit(ep, tail_s, 1)[0] if len(ep) >= 3 else 0.0
    if abs(slope) * (ep[-1] - ep[0]) > band:
        return level, band, "trend"
    return level, band, ""


class OnlineSteadyState:
    """Has a curve settled since the last change? :func:`steady_state`'s criterion, online.

    Fed one point at a time (episode count, team return), it reports converged once the
    smoothed curve of the last ``hold`` episodes is settled by the same rule as the offline
    tail (no trend beyond the band, the band scaled by the larger of the level and the smoothed
    curve's span since the change, its noise term the curve's point-to-point jitter; the
    ``max_noise`` gate as offline, inert at its default) and has stayed inside that band for
    all of them. The runner uses it to switch Adaptive Weighting off (DESIGN.md 2.3).

    Examples:
        >>> d = OnlineSteadyState(hold=2000, window=500)
        >>> d.reset(10_000)
        >>> [d.update(10_000 + 500 * i, 30.0 - 10.0 * 0.5 ** i) for i in range(1, 12)][-1]
        True
    """

    def __init__(
        self,
        *,
        hold: int = 5000,
        window: int = ONLINE_WINDOW,
        tolerance: float = DEFAULTS["tolerance"],
        noise: float = DEFAULTS["noise"],
        max_noise: float = DEFAULTS["max_noise"],
    ) -> None:
        if hold < 1 or window < 1:
            raise ValueError("hold and window must be >= 1 episode")
        self.hold, self.window = hold, window
        self.tolerance, self.noise, self.max_noise = tolerance, noise, max_noise
        self.reset(0)

    def reset(self, episode: int) -> None:
        """Start over at a change."""
        self.since = episode
        self._ep: list[float] = []
        self._y: list[float] = []
        self.converged = False

    def update(self, episode: float, value: float) -> bool:
        """Add a point; returns whether the curve is now settled."""
        if not math.isfinite(value):
            return self.converged
        self._ep.append(float(episode))
        self._y.append(float(value))
        ep = np.asarray(self._ep)
        if ep[-1] - self.since < self.hold + self.window:
            return self.converged
        s = smooth(self._y, _points(ep, self.window))
        recent = ep > ep[-1] - self.hold
        if recent.sum() < 2:
            return self.converged
        level, band, problem = self._judge(ep, s, recent)
        self.converged = not problem and bool((np.abs(s[recent] - level) <= band).all())
        return self.converged

    def _judge(self, ep: np.ndarray, s: np.ndarray, recent: np.ndarray) -> tuple[float, float, str]:
        """Level, band and problem ("" if none) of the last ``hold`` episodes (``recent``) of
        the smoothed curve ``s`` since the change: the offline rule's scale and noise."""
        return _settled(
            ep[recent],
            s[recent],
            self.tolerance,
            self.noise,
            self.max_noise,
            float(s.max() - s.min()),
            _jitter(s),
        )

    def state_dict(self) -> dict:
        return {
            "since": self.since,
            "ep": list(self._ep),
            "y": list(self._y),
            "converged": self.converged,
        }

    def load_state_dict(self, state: dict) -> None:
        self.since, self.converged = state["since"], state["converged"]
        self._ep, self._y = list(state["ep"]), list(state["y"])


def local_optimum_degree(stable_reward: float | None, ma_s_reward: float | None) -> float | None:
    """``sigma = (R - r) / |r|``, ``r`` the MA-S stable reward on the same phase (eq. 16, with
    ``|r|`` in the denominator so that the sign means the same for negative returns)."""
    if stable_reward is None or ma_s_reward is None or ma_s_reward == 0:
        return None
    return (stable_reward - ma_s_reward) / abs(ma_s_reward)


def trapped(sigma: float | None, tau: float = 0.2) -> bool | None:
    """Whether ``sigma <= -tau``: trapped in a local optimum (the paper's tau = 0.2)."""
    return None if sigma is None else sigma <= -tau


def reward_growth_rate(stable_reward: float | None, ma_d_reward: float | None) -> float | None:
    """``(R - R_MA-D) / |R_MA-D|`` (Table 3; ``|.|`` as in :func:`local_optimum_degree`)."""
    if stable_reward is None or ma_d_reward is None or ma_d_reward == 0:
        return None
    return (stable_reward - ma_d_reward) / abs(ma_d_reward)


def efficiency_growth_rate(k: int | None, ma_d_k: int | None) -> float | None:
    """``(k_MA-D - k) / k_MA-D`` (Table 3)."""
    if k is None or ma_d_k is None or ma_d_k == 0:
        return None
    return (ma_d_k - k) / ma_d_k
