"""A report's figures: evaluation curves with CI bands, changes dashed, steady-state starts
starred (the paper's Figures 4, 6, 8 and 9), the AW weights over time, and a tree beside."""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import t as t_dist

from ace_torchrl.experiments.report.runs import TEAMS, RunRecord, load_runs

__all__ = ["plot_aw_weights", "plot_beside", "plot_curves"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _stack(runs: list[RunRecord], curve: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    n = min(len(getattr(r, curve)["episodes"]) for r in runs)
    x = getattr(runs[0], curve)["episodes"][:n]
    return x, np.stack([getattr(r, curve)[key][:n] for r in runs])


def _band(ax, x, ys, color, label) -> np.ndarray:
    mean = np.nanmean(ys, 0)
    ax.plot(x, mean, color=color, label=label, lw=1.4)
    if len(ys) > 1:  # the mean's 95% interval on len(ys) seeds (Student's t)
        half = t_dist.ppf(0.975, len(ys) - 1) * np.nanstd(ys, 0, ddof=1) / math.sqrt(len(ys))
        ax.fill_between(x, mean - half, mean + half, color=color, alpha=0.15, lw=0)
    return mean


def _usable(runs_dir: str | Path) -> dict[str, list[RunRecord]]:
    _, records = load_runs(runs_dir)
    by_label: dict[str, list[RunRecord]] = defaultdict(list)
    for r in records:
        if r.usable:
            by_label[r.label].append(r)
    return dict(sorted(by_label.items()))


def plot_curves(runs_dir: str | Path, out: Path, report: dict[str, Any]) -> list[Path]:
    """Per team: each method's mean evaluation curve with a 95% band over seeds, the changes
    dashed, each seed's steady-state start starred on the mean curve."""
    plt = _plt()
    by_label = _usable(runs_dir)
    paths = []
    for team in TEAMS:
        fig, ax = plt.subplots(figsize=(10, 5))
        for i, (label, runs) in enumerate(by_label.items()):
            color = f"C{i % 10}"
            x, ys = _stack(runs, "eval", team)
            mean = _band(ax, x, ys, color, f"{label} (n={len(runs)})")
            starts = [
                seg[team]["start"]
                for e in report["per_run"].get(label, [])
                for seg in e["segments"][1:]
                if seg[team]["settled"]
            ]
            if starts:
                ax.plot(
                    starts,
                    np.interp(starts, x, mean),
                    marker="*",
                    ms=11,
                    color=color,
                    mec="k",
                    ls="none",
                )
        changes = sorted({c for runs in by_label.values() for r in runs for c in r.changes})
        for change in changes:
            ax.axvline(change, color="0.3", ls="--", lw=1)
        ax.set_xlabel("episodes")
        ax.set_ylabel(f"{team}: deterministic evaluation return (mean over the team)")
        ax.set_title(
            f"{report['preset']} ({report['reward']} reward): {team}; bands 95% over seeds, "
            "stars: steady-state starts, dashed: changes",
            fontsize=10,
        )
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        path = out / f"curves_{team}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_aw_weights(runs_dir: str | Path, out: Path) -> list[Path]:
    """The AW weights' 5/50/95% quantiles over the run per team, for every AW label."""
    plt = _plt()

    def weighted(r: RunRecord) -> bool:  # a method without AW logs empty columns
        return bool(r.aw) and bool(np.isfinite(r.aw.get("aw_weight_q50_hunters", [])).any())

    by_label = {k: v for k, v in _usable(runs_dir).items() if all(weighted(r) for r in v)}
    if not by_label:
        return []
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, team in zip(axes, TEAMS, strict=True):
        for i, (label, runs) in enumerate(by_label.items()):
            color = f"C{i % 10}"
            x, q50 = _stack(runs, "aw", f"aw_weight_q50_{team}")
            _, q05 = _stack(runs, "aw", f"aw_weight_q05_{team}")
            _, q95 = _stack(runs, "aw", f"aw_weight_q95_{team}")
            with warnings.catch_warnings():  # all-NaN stretches: AW inactive there
                warnings.simplefilter("ignore", RuntimeWarning)
                ax.plot(x, np.nanmean(q50, 0), color=color, lw=1.3, label=f"{label} median")
                ax.fill_between(
                    x, np.nanmean(q05, 0), np.nanmean(q95, 0), color=color, alpha=0.15, lw=0
                )
        for change in sorted({c for runs in by_label.values() for r in runs for c in r.changes}):
            ax.axvline(change, color="0.3", ls="--", lw=1)
        ax.set_title(f"AW weights, {team}: median, 5-95% band (mean over seeds)", fontsize=10)
        ax.set_xlabel("episodes")
    axes[0].set_ylabel("weight on the actor loss")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path = out / "aw_weights.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def plot_beside(report: dict[str, Any], beside: dict[str, Any], out: Path) -> list[Path]:
    """Hunters' mean evaluation curves of the methods both trees hold: solid vs dashed."""
    plt = _plt()
    common = sorted(set(report["runs"]) & set(beside["runs"]))
    if not common:
        return []
    fig, ax = plt.subplots(figsize=(10, 5))
    trees = ((report["backend"] or "this tree", report, "-"), (beside["label"], beside, "--"))
    for name, rep, ls in trees:
        by_label = _usable(rep["runs_dir"])
        for i, label in enumerate(common):
            x, ys = _stack(by_label[label], "eval", "hunters")
            ax.plot(
                x,
                np.nanmean(ys, 0),
                color=f"C{i % 10}",
                ls=ls,
                lw=1.4,
                label=f"{label}, {name} (n={len(ys)})",
            )
    ax.set_xlabel("episodes")
    ax.set_ylabel("hunters: deterministic evaluation return")
    ax.set_title(f"{report['preset']}: hunters, {trees[0][0]} (solid) vs {trees[1][0]} (dashed)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "curves_hunters_beside.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
