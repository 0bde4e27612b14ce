"""Detecting an environment change from the reward stream (the paper's future work).

:class:`PageHinkley` runs the two-sided Page-Hinkley test on *innovations*: each new value
minus the value the last ``window`` values' linear trend predicts for it, in units of the
trend residuals' robust spread (scaled median absolute deviation). Co-evolution curves drift
all the time as both teams learn; extrapolating the recent trend keeps that drift out of the
statistic, while a change of the environment, which moves the return distribution within
one batch, accumulates quickly. :func:`match_detections` scores alarms against the true
change episodes (delay, false alarms).

The defaults (window 8, delta 1, threshold 12) were chosen on seed 0 of the VMAS ablation's
MA-D and ES runs (detects the change 1000 episodes late, no false alarm) and a synthetic
drift-then-jump stream; they are a starting point, not a tuned detector.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Sequence

__all__ = ["PageHinkley", "match_detections"]

_MAD_TO_SD = 1.4826  # median absolute deviation -> standard deviation, for normal noise


class PageHinkley:
    """Two-sided Page-Hinkley test on standardised innovations of a stream.

    Keyword Args:
        window: values whose linear trend predicts the next one (>= 3).
        delta: drift allowance per value, in standard deviations.
        threshold: alarm when either cumulative sum exceeds this, in standard deviations.
        min_spread: floor of the reference spread (avoids dividing by ~0 on flat streams).
        refractory: values after an alarm during which no new alarm is raised (the window
            refills with post-change values).

    Examples:
        >>> ph = PageHinkley(window=5, threshold=4.0)
        >>> stream = [10.0, 10.5, 9.5, 10.2, 9.8, 10.1, 9.9] + [20.0] * 5
        >>> [i for i, x in enumerate(stream) if ph.update(x)]
        [7]
    """

    def __init__(
        self,
        *,
        window: int = 8,
        delta: float = 1.0,
        threshold: float = 12.0,
        min_spread: float = 1e-3,
        refractory: int | None = None,
    ) -> None:
        if window < 3:
            raise ValueError(f"window must be >= 3, got {window}")
        if threshold <= 0 or delta < 0:
            raise ValueError("threshold must be > 0 and delta >= 0")
        self.window, self.delta, self.threshold = window, delta, threshold
        self.min_spread = min_spread
        self.refractory = window if refractory is None else refractory
        self.reset()

    def reset(self) -> None:
        self._recent: deque[float] = deque(maxlen=self.window)
        self._up = self._down = 0.0
        self._quiet = 0

    def update(self, value: float) -> bool:
        """Add a value; returns whether it raises an alarm."""
        if not math.isfinite(value):
            return False
        if self._quiet:
            self._quiet -= 1
            self._recent.append(value)
            return False
        if len(self._recent) < self.window:
            self._recent.append(value)
            return False
        predicted, residuals = _linear_fit(list(self._recent))
        centre = statistics.median(residuals)
        spread = _MAD_TO_SD * statistics.median(abs(r - centre) for r in residuals)
        z = (value - predicted) / max(spread, self.min_spread)
        self._up = max(0.0, self._up + z - self.delta)
        self._down = max(0.0, self._down - z - self.delta)
        self._recent.append(value)
        if self._up > self.threshold or self._down > self.threshold:
            self._up = self._down = 0.0
            self._recent.clear()
            self._recent.append(value)
            self._quiet = self.refractory
            return True
        return False

    def state_dict(self) -> dict:
        return {
            "recent": list(self._recent),
            "up": self._up,
            "down": self._down,
            "quiet": self._quiet,
        }

    def load_state_dict(self, state: dict) -> None:
        self._recent = deque(state["recent"], maxlen=self.window)
        self._up, self._down, self._quiet = state["up"], state["down"], state["quiet"]


def _linear_fit(ys: list[float]) -> tuple[float, list[float]]:
    """Least-squares line through ``ys`` at x = 0..n-1: its value at x = n, and residuals."""
    n = len(ys)
    x_mean, y_mean = (n - 1) / 2, sum(ys) / n
    sxx = sum((x - x_mean) ** 2 for x in range(n))
    slope = sum((x - x_mean) * (y - y_mean) for x, y in enumerate(ys)) / sxx
    intercept = y_mean - slope * x_mean
    return intercept + slope * n, [y - (intercept + slope * x) for x, y in enumerate(ys)]


def match_detections(
    detections: Sequence[int], changes: Sequence[int], *, max_delay: int
) -> dict[str, object]:
    """Score alarms against true changes.

    Each change is detected by the first alarm in ``(change, change + max_delay]``, a window
    that ends at the next change (an alarm after it was raised on the next environment's
    episodes); its delay is that alarm's episode minus the change's. Every other alarm is a
    false alarm.
    An alarm *at* the change's episode is one: it was raised on the episodes that end
    there, which the old environment played (the change fires after them).

    Examples:
        >>> match_detections([3000, 10500, 12000], [10000], max_delay=5000)
        {'delays': [500], 'missed': 0, 'false_alarms': 2}
        >>> match_detections([10000], [10000], max_delay=5000)  # before the change fired
        {'delays': [], 'missed': 1, 'false_alarms': 1}
        >>> match_detections([10500, 10500], [10000], max_delay=5000)  # one detects it
        {'delays': [500], 'missed': 0, 'false_alarms': 1}
        >>> match_detections([12500], [10000, 12000], max_delay=5000)  # the second change's
        {'delays': [500], 'missed': 1, 'false_alarms': 0}
    """
    alarms = sorted(detections)
    used: set[int] = set()  # the alarms (their places in ``alarms``) that detected a change
    delays: list[int | None] = []
    ordered = sorted(changes)
    for c, after in zip(ordered, [*ordered[1:], None], strict=True):
        last = c + max_delay if after is None else min(c + max_delay, after)
        hit = next((i for i, d in enumerate(alarms) if c < d <= last and i not in used), None)
        delays.append(None if hit is None else alarms[hit] - c)
        if hit is not None:
            used.add(hit)
    return {  # (by place: a second alarm at a detecting alarm's episode is a false one)
        "delays": [d for d in delays if d is not None],
        "missed": sum(d is None for d in delays),
        "false_alarms": len(alarms) - len(used),
    }
