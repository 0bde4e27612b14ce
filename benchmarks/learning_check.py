"""Does a changed update still learn the same? Runs against a committed report's intervals.

An optimisation that changes floating-point order (fusion, compilation, another product
layout) cannot be checked to float tolerance: the runs diverge chaotically. It must leave
the learning outcome where it was instead. This reads a tree of fresh runs (``ma-d`` seeds
0-2 on the ablation preset, made with the changed code) and checks that their mean hunters'
and prey's final level after the change, and the final cross-play against a random
opponent (TR: the hunters, RT: the prey), lie inside the 95% intervals of the committed
report made with the old code (``reports/ablation/summary.json``).

    ace-torchrl sweep --preset ablation --methods ma-d --seeds 0-2 --runs-dir /tmp/check
    python benchmarks/learning_check.py /tmp/check/ablation   # last line: one JSON object

``all_within`` is the verdict; exit status 1 when a figure falls outside.
"""

from __future__ import annotations

import argparse
import json
import sys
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


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", help="a preset's run tree (<method>/seed<k>/), the new code's")
    parser.add_argument("--reference", default=str(DEFAULT_REFERENCE), help="a summary.json")
    parser.add_argument("--method", default="ma-d")
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    args = parser.parse_args(argv)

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
    if not args.json:
        for name, row in result["figures"].items():
            verdict = "within" if row["within"] else "OUTSIDE"
            print(
                f"{name:20s} {row['ours']:9.3f} (n={row['n']})  reference "
                f"[{row['reference_low']:.3f}, {row['reference_high']:.3f}]  {verdict}"
            )
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    sys.exit(0 if main()["all_within"] else 1)
