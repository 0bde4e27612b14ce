"""Does a changed update still learn the same? Runs against a committed report's intervals.

An optimisation that changes floating-point order (fusion, compilation, another product
layout) cannot be checked to float tolerance: the runs diverge chaotically. It must leave
the learning outcome where it was instead. This reads a tree of fresh runs (``ma-d`` seeds
0-2 on the ablation preset, made with the changed code) and checks that their mean hunters'
and prey's final level after the change, and the final cross-play against a random
opponent (TR: the hunters, RT: the prey), lie inside the 95% intervals of a committed
report (by default ``reports/ablation/summary.json``, rerun on 2026-12-24; the one made
before #11's update paths, which the checks in docs/performance.md used, is
``git show 9f98da3:reports/ablation/summary.json``).

    ace-torchrl sweep --preset ablation --methods ma-d --seeds 0-2 --runs-dir /tmp/check
    python benchmarks/learning_check.py /tmp/check/ablation   # last line: one JSON object

``all_within`` is the verdict; exit status 1 when a figure falls outside.

That check compares one mean with another sample's interval, and a reference made at one
floating-point order is narrower than the outcome's spread over orders: the unchanged eager
update at two torch threads instead of one fails it (docs/performance.md). The two-sample
mode compares the new runs' seeds with a pooled reference of seeds, one tree per
floating-point order it spans:

    python benchmarks/learning_check.py NEW/ablation --reference-runs OLD_1T/ablation OLD_2T/ablation

``--save-reference FILE`` writes the pooled reference's per-seed values, and a later check
takes FILE in place of the trees, so it needs no run tree. A seed whose four figures another
reference tree already gave, exactly, is the same run (a thread count that left the order as
it was) and counts once (``duplicates``). The committed reference,
``benchmarks/learning_reference.json``, is ``ma-d``'s eager seeds 0-4 of 2026-12-17:

    python benchmarks/learning_check.py NEW/ablation --reference-runs benchmarks/learning_reference.json

Per figure it gives the difference of means, its 95% bootstrap interval, and a two-sided
permutation test (``scipy.stats``); the four p-values are Holm-adjusted, and
``no_difference_detected`` (the verdict then, exit status 1 when false) holds when every
adjusted p is at least 0.05. With 5 seeds a side it detects only large shifts: the output
says how large (``detectable_shift``: the shift of one figure that this verdict calls
different 80% of the time, ``detectable_multiplier`` standard errors of the difference,
simulated on normal seeds by :func:`detectable_multiplier`: about 4.9 with 5 seeds a side,
3.9 with 5 against 10; ``None`` where no shift can be, as with 3 seeds a side).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
DEFAULT_REFERENCE = HERE.parent / "reports" / "ablation" / "summary.json"


def figures(report: dict[str, Any], method: str) -> dict[str, dict[str, Any]]:
    """``{figure: {"mean", "low", "high", "n"}}``: final levels after change 1, TR and RT."""
    if method not in report["runs"]:
        raise SystemExit(f"learning_check: no {method!r} runs in {report['runs_dir']!r}")
    teams = report["tables"][0]["teams"]
    out = {f"{team}_final_level": teams[team][method]["final_level"] for team in teams}
    cross = report["final_eval"].get(method, {})
    for pairing in ("TR", "RT"):
        if pairing in cross:
            out[pairing] = cross[pairing]
    return out


def check(ours: dict[str, dict], reference: dict[str, dict]) -> dict[str, Any]:
    """Each figure of ``ours`` (its mean) against ``reference``'s 95% interval."""
    rows = {}
    for name, ref in reference.items():
        if name not in ours:
            continue
        mean = ours[name]["mean"]
        rows[name] = {
            "ours": mean,
            "n": ours[name].get("n"),
            "reference_low": ref["low"],
            "reference_high": ref["high"],
            "reference_n": ref.get("n"),
            "within": bool(ref["low"] <= mean <= ref["high"]),
        }
    missing = sorted(set(reference) - set(rows))
    return {
        "figures": rows,
        "missing": missing,
        "all_within": bool(rows) and not missing and all(r["within"] for r in rows.values()),
    }


FIGURES = ("hunters_final_level", "prey_final_level", "TR", "RT")


def seed_rows(runs: str | Path, method: str) -> tuple[str, dict[int, dict[str, float]]]:
    """The preset, and per seed of ``method`` in one run tree its figures."""
    from ace_torchrl.experiments.report import build_report
    from ace_torchrl.experiments.report.runs import load_runs

    report = build_report(runs)
    if method not in report["per_run"]:
        raise SystemExit(f"learning_check: no {method!r} runs in {str(runs)!r}")
    rows: dict[int, dict[str, float]] = {}
    for entry in report["per_run"][method]:  # segment 1: after the (first) change
        rows[entry["seed"]] = {
            f"{team}_final_level": entry["segments"][1][team]["final_level"]
            for team in ("hunters", "prey")
        }
    _, records = load_runs(runs)
    for r in records:
        final = (r.summary or {}).get("final_eval") if r.usable and r.label == method else None
        for pairing in ("TR", "RT"):
            if final and pairing in final:
                rows.setdefault(r.seed, {})[pairing] = final[pairing]["hunters"]
    return report["preset"], rows


def columns(rows: list[dict[str, float]]) -> dict[str, list[float]]:
    """Each figure's values over the rows that have it."""
    return {name: [row[name] for row in rows if name in row] for name in FIGURES}


def holm(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjustment (family-wise error over the figures)."""
    return holm_array(pvalues).tolist()


def _mean_difference(x, y, axis=-1):
    import numpy as np

    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def _permutation_p(x, y, random_state, batch: int | None = None):
    """Two-sided permutation p of the difference of means along the last axis, batched over
    the others (``batch``: resamples evaluated at a time, for memory): :func:`two_sample`'s
    test, at its resample count."""
    from scipy import stats

    return stats.permutation_test(
        (x, y),
        _mean_difference,
        permutation_type="independent",
        vectorized=True,
        n_resamples=9999,
        batch=batch,
        axis=-1,
        random_state=random_state,
    ).pvalue


@functools.cache
def detectable_multiplier(
    n: int, reference_n: int, tests: int = len(FIGURES), power: float = 0.8, sims: int = 2000
) -> float | None:
    """The shift, in standard errors of the difference, that this check's own verdict calls
    different ``power`` of the time: one figure shifted, the other ``tests - 1`` unchanged,
    the permutation test and Holm's adjustment over the ``tests`` at 0.05, as
    :func:`two_sample` judges. Simulated (``sims`` draws, seed 0) on independent normal
    seeds, ``n`` against ``reference_n``; its Monte-Carlo error at 2,000 draws is about 0.05
    (2-20 s a call, once per ``n`` and ``reference_n`` in a process). ``None`` where no shift reaches it: with 3 seeds
    against 3 the smallest permutation p is 0.1.

    The normal-theory figure, 2.8 standard errors (z quantiles, no adjustment), is what an
    unadjusted z-test at 0.05 would detect; the verdict detects that shift far less often
    (about a quarter of the time with 5 seeds a side), so it is not used.
    """
    import numpy as np

    rng = np.random.default_rng(0)
    x = rng.standard_normal((tests, sims, n))
    y = rng.standard_normal((tests, sims, reference_n))
    se = float(np.sqrt(1 / n + 1 / reference_n))

    def p_values(x, y, seed: int):
        return _permutation_p(x, y, np.random.default_rng(seed), batch=200)

    others = p_values(x[1:], y[1:], seed=1) if tests > 1 else np.empty((0, sims))

    def detected(k: float) -> float:
        shifted = p_values(x[0] + k * se, y[0], seed=2)  # the same draws for every k
        adjusted = holm_array(np.vstack([shifted[None], others]))
        return float(np.mean(adjusted[0] < 0.05))

    low, high = 0.0, 12.0
    if detected(high) < power:
        return None
    for _ in range(10):  # to 0.012 standard errors
        mid = (low + high) / 2
        low, high = (mid, high) if detected(mid) < power else (low, mid)
    return round(high, 2)


def holm_array(pvalues):
    """Holm's step-down adjustment along axis 0 of a ``[tests, ...]`` array: each test's
    ``(tests - rank) * p``, in ascending order of p, capped at 1 and never below the one
    before it."""
    import numpy as np

    p = np.asarray(pvalues, float)
    order = np.argsort(p, axis=0, kind="stable")
    ranked = np.take_along_axis(p, order, axis=0)
    factors = (p.shape[0] - np.arange(p.shape[0])).reshape(-1, *([1] * (p.ndim - 1)))
    stepped = np.minimum(1.0, np.maximum.accumulate(factors * ranked, axis=0))
    out = np.empty_like(p)
    np.put_along_axis(out, order, stepped, axis=0)
    return out


def two_sample(ours: dict[str, list[float]], reference: dict[str, list[float]]) -> dict:
    """Each figure: ours minus the pooled reference, its interval and its permutation p."""
    import numpy as np
    from scipy import stats

    rows: dict[str, dict[str, Any]] = {}
    for name in FIGURES:
        a, b = np.asarray(ours[name], float), np.asarray(reference[name], float)
        if len(a) < 2 or len(b) < 2:
            continue
        rng = np.random.default_rng(0)
        p = float(_permutation_p(a, b, rng))
        boot = stats.bootstrap(
            (a, b), _mean_difference, n_resamples=9999, method="percentile", random_state=rng
        )
        se = float(np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b)))
        k = detectable_multiplier(len(a), len(b))
        rows[name] = {
            "ours": float(a.mean()),
            "n": len(a),
            "reference": float(b.mean()),
            "reference_n": len(b),
            "difference": float(_mean_difference(a, b)),
            "difference_low": float(boot.confidence_interval.low),
            "difference_high": float(boot.confidence_interval.high),
            "p": p,
            "detectable_shift": None if k is None else k * se,
            "detectable_multiplier": k,
        }
    for row, p in zip(rows.values(), holm([r["p"] for r in rows.values()]), strict=True):
        row["p_holm"] = p
        row["different"] = p < 0.05
    missing = sorted(set(FIGURES) - set(rows))
    return {
        "figures": rows,
        "missing": missing,
        "no_difference_detected": bool(rows)
        and not missing
        and not any(r["different"] for r in rows.values()),
    }


def reference_rows(source: str, method: str) -> tuple[str, list[dict[str, Any]]]:
    """A reference's preset and per-seed rows (``{"seed", figure: value}``): a run tree, or a
    JSON file written by ``--save-reference`` (``{"preset", "method", "sources", "rows"}``)."""
    if source.endswith(".json"):
        saved = json.loads(Path(source).read_text())
        if saved.get("method") != method:
            raise SystemExit(
                f"learning_check: {source!r} holds {saved.get('method')!r} seeds, not {method!r}"
            )
        return saved["preset"], list(saved["rows"])
    preset, rows = seed_rows(source, method)
    return preset, [{"seed": seed, **row} for seed, row in sorted(rows.items())]


def provenance(source: str, method: str) -> list[dict[str, Any]]:
    """Where a reference's seeds came from: per run tree, its seeds and the platforms its
    runs recorded (``summary.json``'s ``platform``; ``None`` for runs from before the field).
    A saved file passes on its own sources."""
    if source.endswith(".json"):
        return list(json.loads(Path(source).read_text())["sources"])
    from ace_torchrl.experiments.report.runs import load_runs

    runs = [r for r in load_runs(source)[1] if r.usable and r.label == method]
    platforms = {json.dumps((r.summary or {}).get("platform"), sort_keys=True) for r in runs}
    return [
        {
            "runs": str(source),
            "seeds": sorted(r.seed for r in runs),
            "platforms": [json.loads(p) for p in sorted(platforms)],
        }
    ]


def main_two_sample(args: argparse.Namespace) -> dict[str, Any]:
    pooled: list[dict[str, Any]] = []
    duplicates: list[dict[str, Any]] = []
    seen: set[tuple] = set()
    presets = {}  # the references first: a saved file's refusal comes before any report
    for source in args.reference_runs:
        presets[source], rows = reference_rows(source, args.method)
        for row in rows:
            # a seed whose figures another tree already gave, exactly: the same run (a
            # platform where the change of thread count left the floating-point order as
            # it was), counted once
            key = (row["seed"], *(row.get(name) for name in FIGURES))
            if key in seen:
                duplicates.append({"source": source, "seed": row["seed"]})
            else:
                seen.add(key)
                pooled.append(row)
    preset, ours = seed_rows(args.runs, args.method)
    for source, ref_preset in presets.items():
        if ref_preset != preset:
            raise SystemExit(
                f"learning_check: the runs are preset {preset!r}, the reference "
                f"{source!r} {ref_preset!r}"
            )
    if args.save_reference:
        sources = [s for source in args.reference_runs for s in provenance(source, args.method)]
        saved = {"preset": preset, "method": args.method, "sources": sources}
        Path(args.save_reference).write_text(json.dumps({**saved, "rows": pooled}, indent=1))
    result = two_sample(columns(list(ours.values())), columns(pooled))
    result["duplicates"] = duplicates
    if duplicates and not args.json:
        print(
            f"counted once: {len(duplicates)} reference seed(s) identical to another tree's "
            "(the same run, not another floating-point order)"
        )
    result.update(method=args.method, runs=str(args.runs), reference_runs=args.reference_runs)
    return _emit(
        result,
        args.json,
        lambda row: (
            f"{row['ours']:9.3f} (n={row['n']}) - {row['reference']:9.3f} "
            f"(n={row['reference_n']}) = {row['difference']:8.3f} "
            f"[{row['difference_low']:.3f}, {row['difference_high']:.3f}]  "
            f"p_holm {row['p_holm']:.3f}  "
            + ("DIFFERENT" if row["different"] else "no difference detected")
        ),
    )


def _emit(result: dict[str, Any], quiet: bool, line: Callable[[dict], str]) -> dict[str, Any]:
    """One line per figure (unless ``quiet``), then the JSON object as the last line."""
    if not quiet:
        for name, row in result["figures"].items():
            print(f"{name:20s} {line(row)}")
    print(json.dumps(result))
    return result


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", help="a preset's run tree (<method>/seed<k>/), the new code's")
    parser.add_argument("--reference", default=str(DEFAULT_REFERENCE), help="a summary.json")
    parser.add_argument("--method", default="ma-d")
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    parser.add_argument(
        "--reference-runs",
        nargs="+",
        metavar="TREE",
        help="two-sample mode: the old code's run trees (one per floating-point order) or "
        "--save-reference files, pooled",
    )
    parser.add_argument(
        "--save-reference",
        metavar="FILE",
        help="two-sample mode: also write the pooled reference's per-seed values to FILE",
    )
    args = parser.parse_args(argv)
    if args.save_reference and not args.reference_runs:
        parser.error("--save-reference needs --reference-runs (it saves the pooled reference)")
    if args.reference_runs:
        return main_two_sample(args)

    from ace_torchrl.experiments.report import build_report

    reference_report = json.loads(Path(args.reference).read_text())
    report = build_report(args.runs)
    if report["preset"] != reference_report["preset"]:
        raise SystemExit(
            f"learning_check: the runs are preset {report['preset']!r}, the reference "
            f"{reference_report['preset']!r}"
        )
    result = check(figures(report, args.method), figures(reference_report, args.method))
    result.update(method=args.method, runs=str(args.runs), reference=str(args.reference))
    return _emit(
        result,
        args.json,
        lambda row: (
            f"{row['ours']:9.3f} (n={row['n']})  reference "
            f"[{row['reference_low']:.3f}, {row['reference_high']:.3f}]  "
            + ("within" if row["within"] else "OUTSIDE")
        ),
    )


if __name__ == "__main__":
    out = main()
    sys.exit(0 if out.get("all_within", out.get("no_difference_detected")) else 1)
