"""Statistics over seeds, with the field's libraries: SciPy, lifelines and rliable.

* :func:`mean_ci`: a mean over seeds with SciPy's percentile bootstrap interval.
* :func:`paired_difference`: a method against a baseline *on the same seeds* (seed ``s`` is
  the same run up to the change for every method, DESIGN.md section 4): the mean per-seed
  difference, or the relative difference of the means, with SciPy's paired bootstrap.
* :func:`kaplan_meier`: the number of training ``k`` with censored seeds (a seed that never
  settles is right-censored at its segment's length), as lifelines' Kaplan-Meier median
  with its interval and the censoring count.
* :func:`iqm` and :func:`probability_of_improvement`: rliable's interquartile mean and
  probability of improvement with their stratified-bootstrap intervals (2,000 replications).

Every function returns a plain dict (``mean``/``low``/``high``/``n`` and the like) that goes
into a report's JSON unchanged; for the bootstraps, fewer than two values give no interval
(``None``). :func:`kaplan_meier`'s interval is lifelines' (one seed: ``[k, k]``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["iqm", "kaplan_meier", "mean_ci", "paired_difference", "probability_of_improvement"]

RESAMPLES = 10_000
#: rliable's stratified bootstrap loops in Python: fewer replications keep a report quick.
RLIABLE_RESAMPLES = 2_000


def _finite(values: Sequence[float | None]) -> np.ndarray:
    return np.asarray([float(v) for v in values if v is not None and np.isfinite(v)])


def mean_ci(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean and 95% bootstrap interval (``scipy.stats.bootstrap``, percentile, seeded).

    Examples:
        >>> out = mean_ci([1.0, 2.0, 3.0, None])
        >>> out["mean"], out["n"], out["low"] < 2 < out["high"]
        (2.0, 3, True)
    """
    vals = _finite(values)
    out: dict[str, Any] = {"mean": None, "low": None, "high": None, "n": len(vals)}
    if len(vals) == 0:
        return out
    out["mean"] = float(vals.mean())
    if len(vals) >= 2 and np.ptp(vals) > 0:
        from scipy.stats import bootstrap

        res = bootstrap(
            (vals,),
            np.mean,
            confidence_level=0.95,
            n_resamples=RESAMPLES,
            method="percentile",
            random_state=np.random.default_rng(0),
        )
        out["low"] = float(res.confidence_interval.low)
        out["high"] = float(res.confidence_interval.high)
    elif len(vals) >= 2:
        out["low"] = out["high"] = out["mean"]
    return out


def paired_difference(
    x: Mapping[int, float | None],
    y: Mapping[int, float | None],
    *,
    relative: bool = False,
) -> dict[str, Any]:
    """``x - y`` over the seeds both have, bootstrapped paired (seeds resampled together).

    ``x`` and ``y`` map seed -> value (``None`` or NaN: that seed has no value and the pair
    is left out; ``n`` counts the pairs and ``seeds`` names them). ``relative``: the
    relative difference of the means, ``(mean(x) - mean(y)) / |mean(y)|`` (the paper's
    growth rates and sigma), else the mean of the per-seed differences. A relative one also
    gives ``baseline``, the 95% interval of ``mean(y)`` over the same seeds: where it holds 0,
    resampled denominators near 0 make the ratio's interval meaningless (a verdict then
    cannot be drawn from it).

    Examples:
        >>> d = paired_difference({0: 3.0, 1: 5.0, 2: 4.0}, {0: 1.0, 1: 2.0, 2: 2.0})
        >>> round(d["mean"], 3), d["n"], d["low"] > 0
        (2.333, 3, True)
    """
    seeds = sorted(
        s
        for s in x
        if s in y
        and x[s] is not None
        and y[s] is not None
        and np.isfinite(x[s])
        and np.isfinite(y[s])
    )
    a = np.asarray([float(x[s]) for s in seeds])
    b = np.asarray([float(y[s]) for s in seeds])
    out: dict[str, Any] = {"mean": None, "low": None, "high": None, "n": len(seeds)}
    out["seeds"] = seeds
    if not seeds:
        return out

    def stat(u: np.ndarray, v: np.ndarray, axis: int = -1) -> np.ndarray:
        if relative:
            return (u.mean(axis) - v.mean(axis)) / np.abs(v.mean(axis))
        return (u - v).mean(axis)

    if relative and b.mean() == 0:
        return out
    out["mean"] = float(stat(a, b))
    if len(seeds) >= 2 and (np.ptp(a - b) > 0 or relative):
        from scipy.stats import bootstrap

        res = bootstrap(
            (a, b),
            stat,
            paired=True,
            vectorized=True,
            confidence_level=0.95,
            n_resamples=RESAMPLES,
            method="percentile",
            random_state=np.random.default_rng(0),
        )
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        out["low"], out["high"] = (low, high) if np.isfinite([low, high]).all() else (None, None)
        if relative:
            base = mean_ci(b.tolist())
            out["baseline"] = {"low": base.get("low"), "high": base.get("high")}
    elif len(seeds) >= 2:
        out["low"] = out["high"] = out["mean"]
    return out


def kaplan_meier(durations: Sequence[float | None], settled: Sequence[bool]) -> dict[str, Any]:
    """Kaplan-Meier median of ``durations`` (k) with right-censoring (lifelines).

    ``settled[i]`` False: seed ``i`` never settled and ``durations[i]`` is its censoring
    time (the segment's length). Returns the median (``None`` when more than half are
    censored: the survival curve never falls to 0.5), its 95% interval (``None`` for an
    unbounded end), ``n`` and ``censored``.

    Examples:
        >>> out = kaplan_meier([1000, 2000, 3000, 20000], [True, True, True, False])
        >>> out["median"], out["n"], out["censored"]
        (2000.0, 4, 1)
    """
    pairs = [(float(d), bool(e)) for d, e in zip(durations, settled, strict=True) if d is not None]
    out: dict[str, Any] = {
        "median": None,
        "low": None,
        "high": None,
        "n": len(pairs),
        "censored": sum(not e for _, e in pairs),
    }
    if not pairs:
        return out
    from lifelines import KaplanMeierFitter
    from lifelines.utils import median_survival_times

    kmf = KaplanMeierFitter().fit([d for d, _ in pairs], [e for _, e in pairs])

    def finite(v: float) -> float | None:
        return float(v) if np.isfinite(v) else None

    out["median"] = finite(kmf.median_survival_time_)
    ci = median_survival_times(kmf.confidence_interval_).to_numpy().reshape(-1)
    out["low"], out["high"] = finite(ci[0]), finite(ci[1])
    return out


def _rliable(score_dict: Mapping[str, np.ndarray], func) -> tuple[dict, dict]:
    import warnings

    from rliable import library

    # rliable 1.2's stratified bootstraps draw their indices with np.random.choice, from
    # NumPy's global generator, whatever random_state says: seed that generator for the call
    # (and put the caller's state back), or the intervals change from one report to the next
    state = np.random.get_state()
    np.random.seed(0)
    try:
        with warnings.catch_warnings():  # arch's notice about its future default generator
            warnings.simplefilter("ignore", FutureWarning)
            return library.get_interval_estimates(
                score_dict, func, reps=RLIABLE_RESAMPLES, random_state=np.random.RandomState(0)
            )
    finally:
        np.random.set_state(state)


def iqm(values: Sequence[float | None]) -> dict[str, Any]:
    """rliable's interquartile mean of per-seed scores with its stratified-bootstrap 95% CI.

    Examples:
        >>> round(iqm([1.0, 2.0, 3.0, 4.0, 100.0])["iqm"], 3)
        3.0
    """
    vals = _finite(values)
    out: dict[str, Any] = {"iqm": None, "low": None, "high": None, "n": len(vals)}
    if len(vals) == 0:
        return out
    from rliable import metrics

    point, interval = _rliable(
        {"x": vals.reshape(-1, 1)}, lambda s: np.array([metrics.aggregate_iqm(s)])
    )
    out["iqm"] = float(point["x"][0])
    if len(vals) >= 2:
        out["low"], out["high"] = (float(v) for v in interval["x"][:, 0])
    return out


def probability_of_improvement(
    x: Sequence[float | None], y: Sequence[float | None]
) -> dict[str, Any]:
    """rliable's P(X > Y): the chance a run of method ``x`` scores above one of ``y``.

    Examples:
        >>> round(probability_of_improvement([3.0, 4.0, 5.0], [1.0, 2.0, 3.5])["p"], 3)
        0.889
    """
    a, b = _finite(x), _finite(y)
    out: dict[str, Any] = {"p": None, "low": None, "high": None, "n": [len(a), len(b)]}
    if len(a) == 0 or len(b) == 0:
        return out
    from rliable import metrics

    point, interval = _rliable(
        {"x,y": (a.reshape(-1, 1), b.reshape(-1, 1))},
        lambda s, t: np.array([metrics.probability_of_improvement(s, t)]),
    )
    out["p"] = float(point["x,y"][0])
    if len(a) >= 2 and len(b) >= 2:
        out["low"], out["high"] = (float(v) for v in interval["x,y"][:, 0])
    return out
