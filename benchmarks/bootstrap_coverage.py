"""How often does the reports' "95%" interval hold the truth, at the reports' seed counts?

Every interval in a report is SciPy's percentile bootstrap over seeds (``mean_ci``,
``paired_difference``: 10,000 resamples). With few seeds a percentile bootstrap is too narrow:
it resamples the seeds it has, so it behaves like mean +- 1.96 plug-in standard errors, where
Student's t with n - 1 degrees of freedom asks for 2.78 at n = 5. This script measures it:

- ``coverage``: over ``--trials`` samples of n seeds drawn from a known distribution (normal,
  and a skewed lognormal), the share whose interval holds the true mean, for the reports'
  interval (``percentile``, :func:`ace_torchrl.metrics.mean_ci`) and for Student's t
  interval (``t``, ``scipy.stats.ttest_1samp(...).confidence_interval()``).
- ``decided_claims``: each committed report's claims with a verdict other than *cannot be
  judged*, judged again on Student's t interval of the per-seed differences (the relative
  claims with their denominator, the baseline's mean level, held fixed: if anything narrower
  than the truth): does the verdict stand?

    python benchmarks/bootstrap_coverage.py --json --trials 1000    # one JSON object
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import stats

from ace_torchrl.experiments.report.build import _verdict
from ace_torchrl.metrics import mean_ci

REPORTS = Path(__file__).resolve().parent.parent / "reports"
#: claim key -> (method, baseline, the per-seed quantity, threshold, True for "value <= t")
CLAIMS = {
    "trapped": ("ma-d", "ma-s", "final_level", -0.2, True),
    "reward": ("ace-d", "ma-d", "final_level", 0.25, False),
    "speed": ("ma-s", "ace-d", "k", 0.23, False),  # (k_MA-S - k_ACE-D) / k_MA-S
}


def coverage(n: int, trials: int, dist: str, rng: np.random.Generator) -> dict[str, float]:
    """The share of ``trials`` samples of ``n`` whose interval holds the true mean."""
    draw = {
        "normal": (lambda: rng.normal(0.0, 1.0, n), 0.0),
        "lognormal": (lambda: rng.lognormal(0.0, 1.0, n), float(np.exp(0.5))),
    }
    sample, truth = draw[dist]
    hits = {"percentile": 0, "t": 0}
    for _ in range(trials):
        x = sample()
        ci = mean_ci(list(x))
        hits["percentile"] += ci["low"] <= truth <= ci["high"]
        t = stats.ttest_1samp(x, truth).confidence_interval(0.95)
        hits["t"] += t.low <= truth <= t.high
    return {k: v / trials for k, v in hits.items()}


def _values(report: dict, label: str, change: int, key: str) -> dict[int, float]:
    out = {}
    for entry in report["per_run"].get(label, []):
        if len(entry["segments"]) > change:
            out[entry["seed"]] = entry["segments"][change]["hunters"][key]
    return out


def decided_claims() -> list[dict]:
    """The committed reports' decided claims, judged again on Student's t interval."""
    rows = []
    for path in sorted(REPORTS.glob("*/summary.json")):
        report = json.loads(path.read_text())
        for claim in report.get("claims", []):
            if claim["verdict"] == "cannot be judged" or claim.get("key") not in CLAIMS:
                continue
            method, base, key, threshold, at_most = CLAIMS[claim["key"]]
            a = _values(report, method, claim["change"], key)
            b = _values(report, base, claim["change"], key)
            seeds = sorted(set(a) & set(b))
            diff = np.asarray([a[s] - b[s] for s in seeds], dtype=float)
            scale = abs(np.mean([b[s] for s in seeds]))
            if claim["key"] == "speed":  # (k_MA-S - k_ACE-D) / k_MA-S: the scale is MA-S's
                scale = abs(np.mean([a[s] for s in seeds]))
            t = stats.ttest_1samp(diff, 0.0).confidence_interval(0.95)
            low, high = t.low / scale, t.high / scale
            stat = {"mean": float(diff.mean() / scale), "low": low, "high": high, "n": len(seeds)}
            verdict = _verdict(stat, threshold, at_most=at_most)["verdict"]  # the reports' rule
            rows.append(
                {
                    "report": path.parent.name,
                    "change": claim["change"],
                    "claim": claim["key"],
                    "verdict": claim["verdict"],
                    "percentile": [claim["stat"]["low"], claim["stat"]["high"]],
                    "t": [float(low), float(high)],
                    "t_verdict": verdict,
                    "stands": verdict == claim["verdict"],
                }
            )
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="(the output is always JSON)")
    parser.add_argument("--trials", type=int, default=1000, help="samples per n (default 1000)")
    parser.add_argument("--n", type=int, nargs="+", default=[3, 4, 5, 10, 20])
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error(f"--trials must be at least 1, got {args.trials}")
    if any(n < 2 for n in args.n):
        parser.error(f"--n: every seed count must be at least 2, got {args.n}")
    rng = np.random.default_rng(0)
    out = {
        "trials": args.trials,
        "coverage": {
            dist: {str(n): coverage(n, args.trials, dist, rng) for n in args.n}
            for dist in ("normal", "lognormal")
        },
        "decided_claims": decided_claims(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
