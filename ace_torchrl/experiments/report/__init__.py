"""``ace-torchrl report``: the paper's tables, our statistics and figures from a tree of runs.

Reads ``RUNS_DIR/<label>/seed<k>/`` (one preset, one protocol: runs whose reward,
evaluation or MADDPG settings differ are refused, naming them), and computes on each run's
deterministic evaluation curve, per change and team, the steady state, the final level, R
and k (:mod:`ace_torchrl.metrics`). Per method: means with bootstrap intervals, rliable's
IQM, k as a Kaplan-Meier median with its censoring count, and paired differences against
MA-D and MA-S (seed s is the same run up to the change for every method). Then the paper's
three claims with a verdict each, the premise (was each team settled before each change?),
the final cross-play evaluation, ACE-D's AW variants, and optionally another tree beside.

* :mod:`~ace_torchrl.experiments.report.runs`: reading runs, the protocol check;
* :mod:`~ace_torchrl.experiments.report.build`: the numbers;
* :mod:`~ace_torchrl.experiments.report.pairing`: whether each seed is the same run up to the
  change for every method, checked on the recorded curves;
* :mod:`~ace_torchrl.experiments.report.markdown`, :mod:`~ace_torchrl.experiments.report.figures`:
  ``summary.md`` and the PNGs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ace_torchrl.experiments.report.build import CLAIMS, build_report
from ace_torchrl.experiments.report.figures import plot_aw_weights, plot_beside, plot_curves
from ace_torchrl.experiments.report.markdown import markdown
from ace_torchrl.experiments.report.paper import PAPER
from ace_torchrl.experiments.report.runs import PROTOCOL_FIELDS, RunRecord, load_runs

__all__ = [
    "CLAIMS",
    "PAPER",
    "PROTOCOL_FIELDS",
    "RunRecord",
    "build_report",
    "load_runs",
    "write_report",
]


def write_report(
    report: dict[str, Any], out_dir: str | Path, *, beside: dict[str, Any] | None = None
) -> Path:
    """``summary.json``, ``summary.md`` and the figures into ``out_dir``; returns it."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if beside is not None:
        report = dict(report, beside=beside)
    (out / "summary.json").write_text(json.dumps(report, indent=2, default=str))
    figures = plot_curves(report["runs_dir"], out, report)
    figures += plot_aw_weights(report["runs_dir"], out)
    if beside is not None:
        figures += plot_beside(report, beside, out)
    (out / "summary.md").write_text(markdown(report, figures))
    return out
