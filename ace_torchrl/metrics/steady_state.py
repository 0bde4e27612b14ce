"""The paper's metrics (Table 2, eq. 16) as pure functions on reward curves.

A *curve* is a pair of arrays: the episode count at each point (increasing) and the team
return at that point (``metrics.csv``'s ``episodes`` and ``hunters_return``). A *segment* is
the part of a curve between a change and the next change (or the end).

Steady state (DESIGN.md section 4): on the smoothed segment, the first point from which the
curve stays inside a band around its final level until the segment ends. The final level is
the mean of the segment's last ``tail`` fraction; the band's half-width is
``max(tolerance * |level|, noise * std(tail))``, so a noisy tail widens it. The start is
*not reached* (``None``, with a reason) when the segment is too short, when it never leaves
the band at all (flat: no transient to measure), when the tail's own noise exceeds
``max_noise * |level|`` (noisy), when the tail still trends by more than the band (never
settling), when the curve only enters the band inside the tail itself, or when fewer than
``min_transient`` of the points before the start lie outside the band (no transient: the
excursions are scattered noise, as on a noisy flat curve, not a curve settling).

Stable reward ``R``: mean raw return from the steady-state start to the segment end.
Number of training ``k``: episodes from the change to the steady-state start.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "OnlineSteadyState",
    "SteadyState",
    "efficiency_growth_rate",
    "local_optimum_degree",
    "reward_growth_rate",
    "smooth",
    "steady_state",
    "trapped",
]

#: Defaults, in the curve's own units (episodes); see :func:`steady_state`.
DEFAULTS = {
    "window": 1500,
    "tail": 0.25,
    "tolerance": 0.1,
    "noise": 2.0,
    "max_noise": 0.5,
    "min_points": 8,
    "min_transient": 0.5,
}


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
    """Where a segment settles: ``start`` (episode) or ``None`` with a ``reason``."""

    change: int
    end: int
    start: int | None
    stable_reward: float | None
    k: int | None
    level: float | None
    band: float | None
    reason: str = ""

    @property
    def reached(self) -> bool:
        return self.start is not None

    def to_dict(self) -> dict:
        return asdict(self)


def _points_per_window(episodes: np.ndarray, window_episodes: int) -> int:
    if len(episodes) < 2:
        return 1
    step = float(np.median(np.diff(episodes)))
    return max(1, round(window_episodes / max(step, 1e-9)))


def steady_state(
    episodes: Sequence[float],
    values: Sequence[float],
    *,
    change: int,
    end: int | None = None,
    window: int = DEFAULTS["window"],
    tail: float = DEFAULTS["tail"],
    tolerance: float = DEFAULTS["tolerance"],
    noise: float = DEFAULTS["noise"],
    max_noise: float = DEFAULTS["max_noise"],
    min_points: int = DEFAULTS["min_points"],
    min_transient: float = DEFAULTS["min_transient"],
) -> SteadyState:
    """The steady state of the segment ``(change, end]`` of a curve; see the module docstring.

    Args:
        episodes, values: the curve.
        change: the episode of the change that starts the segment (0 for the first phase).
        end: the last episode of the segment (default: the curve's end).
        window: smoothing window, in episodes.
        tail: fraction of the segment that defines its final level.
        tolerance: band half-width relative to ``|level|``.
        noise: band half-width in standard deviations of the smoothed tail (the larger wins).
        max_noise: the tail's noise above ``max_noise * |level|`` makes the segment "noisy".
        min_points: fewer points in the segment make it "short".
        min_transient: the fraction of the points before the start that must lie outside
            the band; below it the segment has "no transient" (0 turns the check off).

    Examples:
        >>> import numpy as np
        >>> ep = np.arange(0, 30_000, 500) + 500
        >>> curve = np.where(ep <= 10_000, 20.0, 30.0 - 10.0 * np.exp(-(ep - 10_000) / 2000))
        >>> s = steady_state(ep, curve, change=10_000, window=500)
        >>> s.reached, s.k, round(s.stable_reward, 1)
        (True, 2500, 29.6)
        >>> steady_state(ep, np.full(60, 5.0), change=10_000).reason
        'flat'
    """
    if not 0 < tail < 1:
        raise ValueError(f"tail must be in (0, 1), got {tail}")
    if not 0 <= min_transient <= 1:
        raise ValueError(f"min_transient must be in [0, 1], got {min_transient}")
    if tolerance < 0 or noise < 0:
        raise ValueError("tolerance and noise must be >= 0")
    ep = np.asarray(episodes, dtype=float)
    y = np.asarray(values, dtype=float)
    if ep.shape != y.shape:
        raise ValueError(
            f"episodes and values must have the same length, got {ep.shape} and {y.shape}"
        )
    end = int(ep.max()) if end is None and len(ep) else int(end or 0)
    keep = (ep > change) & (ep <= end) & np.isfinite(y)
    ep, y = ep[keep], y[keep]

    def none(reason: str, level=None, band=None) -> SteadyState:
        return SteadyState(change, end, None, None, None, level, band, reason)

    if len(ep) < min_points:
        return none("short")
    s = smooth(y, _points_per_window(ep, window))
    n_tail = max(2, math.ceil(tail * len(s)))
    tail_s = s[-n_tail:]
    level, band, problem = _settled(ep[-n_tail:], tail_s, tolerance, noise, max_noise)
    if problem:
        return none(problem, level, band)
    outside = np.abs(s - level) > band
    if not outside.any():
        return none("flat", level, band)
    first = int(np.nonzero(outside)[0][-1]) + 1  # the point after the last excursion
    if first >= len(s) - n_tail + 1:
        return none("settles only in the tail", level, band)
    if outside[:first].mean() < min_transient:
        return none("no transient", level, band)
    start = int(ep[first])
    return SteadyState(change, end, start, float(y[first:].mean()), start - change, level, band)


def _settled(
    ep: np.ndarray, tail_s: np.ndarray, tolerance: float, noise: float, max_noise: float
) -> tuple[float, float, str]:
    """Level and band of a smoothed tail, and why it is not settled ("" if it is)."""
    level = float(tail_s.mean())
    spread = float(tail_s.std())
    band = max(tolerance * abs(level), noise * spread)
    if spread > max_noise * abs(level):
        return level, band, "noisy"
    slope = np.polyfit(ep, tail_s, 1)[0] if len(ep) >= 3 else 0.0
    if abs(slope) * (ep[-1] - ep[0]) > band:
        return level, band, "trend"
    return level, band, ""


class OnlineSteadyState:
    """Has a curve settled since the last change? :func:`steady_state`'s criterion, online.

    Fed one point at a time (episode count, team return), it reports converged once the
    smoothed curve of the last ``hold`` episodes is settled by the same rule as the offline
    tail (not noisy, no trend beyond the band) and has stayed inside that band for all of
    them. The runner uses it to switch Adaptive Weighting off (DESIGN.md 2.3).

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
        window: int = DEFAULTS["window"],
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
        s = smooth(self._y, _points_per_window(ep, self.window))
        recent = ep > ep[-1] - self.hold
        if recent.sum() < 2:
            return self.converged
        level, band, problem = _settled(
            ep[recent], s[recent], self.tolerance, self.noise, self.max_noise
        )
        self.converged = not problem and bool((np.abs(s[recent] - level) <= band).all())
        return self.converged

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
    """``sigma = (R - r) / r``, ``r`` the MA-S stable reward on the same phase (eq. 16)."""
    if stable_reward is None or ma_s_reward is None or ma_s_reward == 0:
        return None
    return (stable_reward - ma_s_reward) / abs(ma_s_reward)


def trapped(sigma: float | None, tau: float = 0.2) -> bool | None:
    """Whether ``sigma <= -tau``: trapped in a local optimum (the paper's tau = 0.2)."""
    return None if sigma is None else sigma <= -tau


def reward_growth_rate(stable_reward: float | None, ma_d_reward: float | None) -> float | None:
    """``(R - R_MA-D) / R_MA-D`` (Table 3)."""
    if stable_reward is None or ma_d_reward is None or ma_d_reward == 0:
        return None
    return (stable_reward - ma_d_reward) / abs(ma_d_reward)


def efficiency_growth_rate(k: int | None, ma_d_k: int | None) -> float | None:
    """``(k_MA-D - k) / k_MA-D`` (Table 3)."""
    if k is None or ma_d_k is None or ma_d_k == 0:
        return None
    return (ma_d_k - k) / ma_d_k
