"""How often ``learning_check.py``'s interval mode rejects an update that changed nothing.

That mode asks whether the new runs' mean lies inside the 95% interval of the reference
runs' mean (percentile bootstrap, as ``reports/*/summary.json``'s intervals). When both
samples come from the very same distribution, the new mean still carries its own sampling
error, so it falls outside far more often than 5% of the time. This draws both samples from
one normal distribution ``--sims`` times and counts:

    python benchmarks/learning_check_null.py [--n 5] [--sims 2000]   # last line: JSON

``outside_rate`` is the share of draws with the new mean outside; ``any_of_four`` the share
with at least one of four independent figures outside (the check reads four).
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def null_rate(n: int, sims: int, resamples: int = 10_000, seed: int = 0) -> dict[str, Any]:
    import numpy as np
    from scipy import stats

    rng = np.random.default_rng(seed)
    outside = 0
    for _ in range(sims):
        reference, new = rng.standard_normal(n), rng.standard_normal(n)
        ci = stats.bootstrap(
            (reference,), np.mean, method="percentile", n_resamples=resamples, random_state=rng
        ).confidence_interval
        outside += not ci.low <= new.mean() <= ci.high
    rate = outside / sims
    return {
        "n": n,
        "sims": sims,
        "resamples": resamples,
        "outside_rate": round(rate, 4),
        "any_of_four": round(1 - (1 - rate) ** 4, 4),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=5, help="seeds per side")
    parser.add_argument("--sims", type=int, default=2000)
    parser.add_argument("--resamples", type=int, default=10_000)
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    args = parser.parse_args(argv)
    if args.n < 2 or args.sims < 1 or args.resamples < 1:
        raise SystemExit("learning_check_null: --n must be >= 2, --sims and --resamples >= 1")
    result = null_rate(args.n, args.sims, args.resamples)
    if not args.json:
        print(
            f"{result['outside_rate']:.1%} of unchanged {args.n}-seed means fall outside the "
            f"reference's 95% interval; {result['any_of_four']:.1%} fail one of four figures"
        )
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
