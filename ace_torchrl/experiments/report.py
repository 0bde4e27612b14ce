"""``ace-torchrl report``: the paper's tables and figures from a tree of runs.

Reads ``RUNS_DIR/<label>/seed<k>/`` (one preset), computes per run and per change the
steady state of the hunters' and the prey's curves (:mod:`ace_torchrl.metrics`), and per
method the mean and a 95% confidence interval over seeds of the stable reward ``R``, the
final level, the local-optimum degree ``sigma`` (against MA-S), the number of training
``k``, and the reward and efficiency growth rates (against MA-D), in the layout of the
paper's Table 3 with the paper's own numbers beside. Then the change-detection scores, the
final cross-play evaluation (``TT``, ``TR``, ``RT``, ``RR`` from each run's
``summary.json``), ACE-D's AW modes side by side, and optionally another tree (``beside``,
e.g. the other backend). Intervals are SciPy's bootstrap (``scipy.stats.bootstrap``,
percentile method, 10,000 resamples, seeded); with one value there is no interval. A run
that is partial (no ``summary.json``) or corrupt is listed as such and never averaged in.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ace_torchrl.experiments.config import ConfigError
from ace_torchrl.metrics import (
    efficiency_growth_rate,
    local_optimum_degree,
    match_detections,
    reward_growth_rate,
    steady_state,
    trapped,
)

__all__ = ["PAPER", "RunRecord", "build_report", "load_runs", "write_report"]


def _row(R: float, sigma: float, k: int, rgr: float, egr: float) -> dict[str, Any]:
    return {"R": R, "sigma": sigma, "trapped": sigma <= -0.2, "k": k, "rgr": rgr, "egr": egr}


#: The paper's Tables 3-6 per preset and change (1-based): R, sigma, trapped, k, reward and
#: efficiency growth rates (%) against MA-D. Table 6's "Original" rows (before any change)
#: have no counterpart in our per-change tables and are left out. As printed, including the
#: two entries inconsistent with the paper's own R column: Table 3's ES reward growth rate
#: (8.5%; (26.46 - 23.64) / 23.64 is 11.9%) and Table 6's ACE-D sigma (-0.032;
#: (30.37 - 31.28) / 31.28 is -0.029).
PAPER: dict[str, dict[int, dict[str, dict[str, Any]]]] = {
    "ablation": {  # Table 3
        1: {
            "ma-s": _row(31.28, 0.0, 13, 32.32, -85.71),
            "ma-d": _row(23.64, -0.244, 7, 0.0, 0.0),
            "es": _row(26.46, -0.154, 9, 8.5, -28.6),
            "aw": _row(29.48, -0.058, 16, 24.7, -128.6),
            "ace-d": _row(29.56, -0.055, 6, 25.0, 14.3),
        }
    },
    "obstacles": {  # Table 4, scenario 1
        1: {
            "ma-s": _row(31.28, 0.0, 13, 34.89, -225.0),
            "ma-d": _row(23.19, -0.259, 4, 0.0, 0.0),
            "ace-d": _row(30.77, -0.016, 8, 32.69, -100.0),
        }
    },
    "agents_bunker": {  # Table 4, scenario 2
        1: {
            "ma-s": _row(33.9, 0.0, 21, 122.6, -320.0),
            "ma-d": _row(15.23, -0.551, 5, 0.0, 0.0),
            "ace-d": _row(35.98, 0.061, 11, 136.2, -120.0),
        }
    },
    "compound": {  # Table 4, scenario 3
        1: {
            "ma-s": _row(43.22, 0.0, 22, 44.69, -175.0),
            "ma-d": _row(29.87, -0.309, 8, 0.0, 0.0),
            "ace-d": _row(41.93, -0.03, 9, 40.37, -12.5),
        }
    },
    "continuous_1": {  # Table 5
        1: {
            "ma-s": _row(32.08, 0.0, 18, 32.51, -157.1),
            "ma-d": _row(24.21, -0.245, 7, 0.0, 0.0),
            "ace-d": _row(35.01, 0.091, 9, 44.61, -28.57),
        },
        2: {
            "ma-s": _row(31.28, 0.0, 13, 31.48, -160.0),
            "ma-d": _row(23.79, -0.239, 5, 0.0, 0.0),
            "ace-d": _row(33.54, 0.072, 10, 40.98, -100.0),
        },
    },
    "continuous_2": {  # Table 6
        2: {
            "ma-s": _row(31.28, 0.0, 13, 34.71, -160.0),
            "ma-d": _row(23.22, -0.258, 5, 0.0, 0.0),
            "ace-d": _row(30.37, -0.032, 9, 30.79, -80.0),
        }
    },
}
TEAMS = ("hunters", "prey")


@dataclass
class RunRecord:
    """One run directory: its config, curve and summary, or why it cannot be used."""

    path: Path
    label: str
    seed: int | None
    config: dict[str, Any] = field(default_factory=dict)
    curve: dict[str, np.ndarray] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    problem: str = ""

    @property
    def usable(self) -> bool:
        return not self.problem


def _read_run(path: Path, label: str) -> RunRecord:
    seed = int(path.name[4:]) if path.name.startswith("seed") and path.name[4:].isdigit() else None
    rec = RunRecord(path, label, seed)
    try:
        rec.config = json.loads((path / "config.json").read_text())
    except FileNotFoundError:
        rec.problem = "corrupt: no config.json"
        return rec
    except json.JSONDecodeError as err:
        rec.problem = f"corrupt: config.json is not JSON ({err.msg})"
        return rec
    try:
        with open(path / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        need = ("episodes", "hunters_return", "prey_return")
        if not rows or any(k not in rows[0] for k in need):
            rec.problem = "corrupt: metrics.csv lacks episodes/returns"
            return rec
        rec.curve = {
            "episodes": np.array([float(r["episodes"]) for r in rows]),
            "hunters": np.array([float(r["hunters_return"] or "nan") for r in rows]),
            "prey": np.array([float(r["prey_return"] or "nan") for r in rows]),
        }
    except (FileNotFoundError, ValueError) as err:
        rec.problem = f"corrupt: metrics.csv unreadable ({err})"
        return rec
    try:
        rec.summary = json.loads((path / "summary.json").read_text())
    except FileNotFoundError:
        rec.problem = f"partial: no summary.json ({int(rec.curve['episodes'][-1])} episodes so far)"
    except json.JSONDecodeError:
        rec.problem = "corrupt: summary.json is not JSON"
    return rec


def load_runs(runs_dir: str | Path) -> tuple[str, list[RunRecord]]:
    """The preset and every run under ``runs_dir`` (``<label>/seed<k>``).

    Raises ``ConfigError`` when there is no run, or runs of several presets (or backends)
    are mixed.
    """
    root = Path(runs_dir)
    if not root.is_dir():
        raise ConfigError(f"runs directory {str(root)!r} does not exist")
    records = [
        _read_run(seed_dir, label_dir.name)
        for label_dir in sorted(p for p in root.iterdir() if p.is_dir())
        for seed_dir in sorted(
            p for p in label_dir.iterdir() if p.is_dir() and p.name.startswith("seed")
        )
    ]
    if not records:
        raise ConfigError(
            f"runs directory {str(root)!r} holds no runs (expected <method>/seed<k>/)"
        )
    for key in ("preset", "backend"):
        values = {r.config.get(key) for r in records if r.config}
        if len(values) > 1:
            mixed = sorted(
                f"{r.label}/{r.path.name}: {r.config.get(key)}" for r in records if r.config
            )
            raise ConfigError(
                f"runs of several {key}s are mixed in {str(root)!r} (report them apart; "
                f"use --beside for another backend): {mixed}"
            )
    presets = {r.config.get("preset") for r in records if r.config}
    if not presets:
        raise ConfigError(f"no readable run in {str(root)!r}")
    return presets.pop(), records


def _ci(values: list[float]) -> dict[str, Any]:
    """Mean and 95% bootstrap CI (SciPy) of ``values``; ``n`` counts them."""
    vals = [v for v in values if v is not None and math.isfinite(v)]
    out: dict[str, Any] = {"mean": None, "low": None, "high": None, "n": len(vals)}
    if not vals:
        return out
    out["mean"] = float(np.mean(vals))
    if len(vals) >= 2 and np.ptp(vals) > 0:
        from scipy.stats import bootstrap

        res = bootstrap(
            (np.asarray(vals),),
            np.mean,
            confidence_level=0.95,
            n_resamples=10_000,
            method="percentile",
            random_state=np.random.default_rng(0),
        )
        out["low"], out["high"] = (
            float(res.confidence_interval.low),
            float(res.confidence_interval.high),
        )
    elif len(vals) >= 2:
        out["low"] = out["high"] = out["mean"]
    return out


def _segments(record: RunRecord) -> list[tuple[int, int]]:
    changes = [c["episode"] for c in record.summary.get("changes", [])]
    end = int(record.summary["episodes"])
    bounds = [*changes, end]
    return [(bounds[i], bounds[i + 1]) for i in range(len(changes))]


def build_report(runs_dir: str | Path, **steady_kwargs: Any) -> dict[str, Any]:
    """The whole report as a JSON-friendly dict (see the module docstring)."""
    preset, records = load_runs(runs_dir)
    usable = [r for r in records if r.usable]
    by_label: dict[str, list[RunRecord]] = defaultdict(list)
    for r in usable:
        by_label[r.label].append(r)
    per_run: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for label, runs in by_label.items():
        for r in runs:
            entry = {"seed": r.seed, "changes": []}
            for change, end in _segments(r):
                seg = {"change": change, "end": end}
                for team in TEAMS:
                    st = steady_state(
                        r.curve["episodes"], r.curve[team], change=change, end=end, **steady_kwargs
                    )
                    seg[team] = st.to_dict()
                entry["changes"].append(seg)
            if r.summary.get("detections") or r.config.get("method") == "ace-d-auto":
                changes = [c["episode"] for c in r.summary.get("changes", [])]
                entry["detection"] = match_detections(
                    r.summary.get("detections", []), changes, max_delay=5000
                )
            per_run[label].append(entry)

    n_changes = max((len(e["changes"]) for runs in per_run.values() for e in runs), default=0)
    tables = []
    for ci in range(n_changes):
        table = {"change": ci + 1, "teams": {}}
        for team in TEAMS:

            def values(label: str, key: str, ci: int = ci, team: str = team) -> list[Any]:
                return [
                    e["changes"][ci][team][key]
                    for e in per_run.get(label, [])
                    if len(e["changes"]) > ci
                ]

            r_mas = _ci(values("ma-s", "stable_reward"))["mean"]
            r_mad = _ci(values("ma-d", "stable_reward"))["mean"]
            k_mad = _ci(values("ma-d", "k"))["mean"]
            rows = {}
            for label in sorted(per_run):
                rs, ks = values(label, "stable_reward"), values(label, "k")
                sigmas = [local_optimum_degree(v, r_mas) for v in rs]
                rows[label] = {
                    "R": _ci(rs),
                    "level": _ci(values(label, "level")),
                    "sigma": _ci(sigmas),
                    "trapped": trapped(_ci(sigmas)["mean"]),
                    "trapped_seeds": sum(bool(trapped(s)) for s in sigmas if s is not None),
                    "k": _ci(ks),
                    "k_reached": f"{sum(k is not None for k in ks)}/{len(ks)}",
                    "reward_growth_rate": _ci([reward_growth_rate(v, r_mad) for v in rs]),
                    "efficiency_growth_rate": _ci([efficiency_growth_rate(k, k_mad) for k in ks]),
                    "n": len(rs),
                }
            table["teams"][team] = rows
        tables.append(table)
    final_eval = _final_eval(by_label)
    return {
        "preset": preset,
        "backend": next((r.config.get("backend") for r in records if r.config), None),
        "runs_dir": str(runs_dir),
        "runs": {label: len(v) for label, v in by_label.items()},
        "excluded": [
            {"run": f"{r.label}/{r.path.name}", "problem": r.problem}
            for r in records
            if not r.usable
        ],
        "steady_state_parameters": steady_kwargs
        or "defaults (ace_torchrl.metrics.steady_state.DEFAULTS)",
        "ci": "95% bootstrap interval of the mean over seeds (scipy.stats.bootstrap, percentile, 10,000 resamples)",
        "per_run": per_run,
        "tables": tables,
        "claims": _claims(tables),
        "final_eval": final_eval,
        "aw_modes": _aw_modes(by_label, tables, final_eval),
        "paper": PAPER.get(preset, {}),
    }


def _aw_modes(
    by_label: dict[str, list[RunRecord]],
    tables: list[dict[str, Any]],
    final_eval: dict[str, Any],
) -> dict[str, Any] | None:
    """ACE-D's Adaptive Weighting modes side by side, when the tree holds more than one.

    Per mode (``aw_mode`` of the runs' config, unset meaning ``DEFAULT_AW_MODE``): the
    hunters' R and both teams' final levels after change 1, and the final cross-play returns
    TR (trained hunters against random prey: the hunters' skill, higher is better) and RT
    (random hunters against the trained prey: the prey's skill, lower is better). ``best``
    names the mode that wins each measure.
    """
    from ace_torchrl.objectives import DEFAULT_AW_MODE

    modes: dict[str, str] = {}
    for label, runs in by_label.items():
        cfg_modes = {r.config.get("aw_mode") or DEFAULT_AW_MODE for r in runs}
        if all(r.config.get("method") == "ace-d" for r in runs) and len(cfg_modes) == 1:
            modes[label] = cfg_modes.pop()
    if len(set(modes.values())) < 2 or not tables:
        return None
    first = tables[0]["teams"]
    rows = {}
    for label, mode in sorted(modes.items(), key=lambda kv: kv[1]):
        ev = final_eval.get(label, {})
        rows[mode] = {
            "label": label,
            "n": len(by_label[label]),
            "hunters_R": first["hunters"][label]["R"],
            "hunters_level": first["hunters"][label]["level"],
            "prey_level": first["prey"][label]["level"],
            "TR": ev.get("TR", _ci([])),
            "RT": ev.get("RT", _ci([])),
        }

    def best(key: str, higher: bool) -> str | None:
        scored = [(m, r[key]["mean"]) for m, r in rows.items() if r[key]["mean"] is not None]
        if not scored:
            return None
        return (max if higher else min)(scored, key=lambda mv: mv[1])[0]

    return {
        "default": DEFAULT_AW_MODE,
        "rows": rows,
        "best": {
            "hunters_R": best("hunters_R", True),
            "hunters_level": best("hunters_level", True),
            "prey_level": best("prey_level", True),
            "TR": best("TR", True),
            "RT": best("RT", False),
        },
    }


def _final_eval(by_label: dict[str, list[RunRecord]]) -> dict[str, Any]:
    """Per label and pairing (TT, TR, RT, RR), the hunters' final cross-play return over seeds.

    Runs without a ``final_eval`` in their summary are left out of that label's ``n``.
    """
    out: dict[str, Any] = {}
    for label, runs in sorted(by_label.items()):
        evals = [r.summary["final_eval"] for r in runs if r.summary.get("final_eval")]
        if evals:
            out[label] = {
                pair: _ci([e[pair]["hunters"] for e in evals if pair in e])
                for pair in ("TT", "TR", "RT", "RR")
            }
            out[label]["n"] = len(evals)
    return out


def _claims(tables: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The paper's three claims, judged on the hunters' curves after each change."""
    out = []
    for table in tables:
        rows = table["teams"]["hunters"]
        c = table["change"]

        def mean(label: str, key: str, rows: dict = rows) -> float | None:
            return rows.get(label, {}).get(key, {}).get("mean")

        lv_s, lv_d, lv_a = mean("ma-s", "level"), mean("ma-d", "level"), mean("ace-d", "level")
        sigma = mean("ma-d", "sigma")
        out.append(
            _claim(
                c,
                "MA-D falls into a local optimum (sigma <= -0.2)",
                None if sigma is None else sigma <= -0.2,
                f"MA-D sigma = {_fmt(sigma)}; on the final levels: {_fmt(local_optimum_degree(lv_d, lv_s))}",
            )
        )
        rgr = mean("ace-d", "reward_growth_rate")
        out.append(
            _claim(
                c,
                "ACE-D's stable reward is at least 25% above MA-D's",
                None if rgr is None else rgr >= 0.25,
                f"ACE-D reward growth rate over MA-D = {_fmt(rgr, pct=True)}; on the final "
                f"levels: {_fmt(reward_growth_rate(lv_a, lv_d), pct=True)}",
            )
        )
        k_s, k_a = mean("ma-s", "k"), mean("ace-d", "k")
        faster = None if k_s is None or k_a is None or k_s == 0 else (k_s - k_a) / k_s
        out.append(
            _claim(
                c,
                "ACE-D reaches steady state at least 23% sooner than MA-S",
                None if faster is None else faster >= 0.23,
                f"(k_MA-S - k_ACE-D) / k_MA-S = {_fmt(faster, pct=True)} (k: MA-S {_fmt(k_s, 0)}, ACE-D {_fmt(k_a, 0)} episodes)",
            )
        )
    return out


def _claim(change: int, text: str, holds: bool | None, evidence: str) -> dict[str, Any]:
    verdict = "cannot be judged" if holds is None else "supported" if holds else "not supported"
    return {"change": change, "claim": text, "verdict": verdict, "evidence": evidence}


def _fmt(v: float | None, digits: int = 3, *, pct: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{100 * v:.1f}%" if pct else f"{v:.{digits}f}"


def _cell(stat: dict[str, Any], digits: int = 2, *, pct: bool = False, missing: str = "n/a") -> str:
    if stat["mean"] is None:
        return missing
    scale = 100 if pct else 1
    unit = "%" if pct else ""
    text = f"{scale * stat['mean']:.{digits}f}{unit}"
    if stat["low"] is not None:
        text += f" [{scale * stat['low']:.{digits}f}, {scale * stat['high']:.{digits}f}]"
    return text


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
    if beside is not None:
        figures += plot_beside(report, beside, out)
    (out / "summary.md").write_text(_markdown(report, figures))
    return out


def _table_md(rows: dict[str, Any], paper: dict[str, Any]) -> list[str]:
    lines = [
        "| method | n | R | final level | sigma | trapped | k (episodes) | reward growth | efficiency growth | paper: R, sigma, trapped, k, growths |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, row in rows.items():
        p = paper.get(label)
        paper_text = (
            f"{p['R']}, {p['sigma']}, {'yes' if p['trapped'] else 'no'}, {p['k']}, {p['rgr']}%, {p['egr']}%"
            if p
            else ""
        )
        trapped_text = "n/a" if row["trapped"] is None else ("yes" if row["trapped"] else "no")
        lines.append(
            f"| {label} | {row['n']} | {_cell(row['R'], missing='not reached')} | "
            f"{_cell(row.get('level', {'mean': None}))} | {_cell(row['sigma'], 3)} | "
            f"{trapped_text} ({row['trapped_seeds']}/{row['n']} seeds) | "
            f"{_cell(row['k'], 0, missing='not reached')} ({row['k_reached']} reached) | "
            f"{_cell(row['reward_growth_rate'], 1, pct=True)} | {_cell(row['efficiency_growth_rate'], 1, pct=True)} | {paper_text} |"
        )
    return lines


def _tree_name(report: dict[str, Any]) -> str:
    backend = report.get("backend")
    return backend.upper() if backend else "this tree"


def _markdown(report: dict[str, Any], figures: list[Path]) -> str:
    lines = [
        f"# Report: preset `{report['preset']}`",
        "",
        f"Runs: {', '.join(f'{k} x{v}' for k, v in sorted(report['runs'].items()))}. "
        f"Values are means over seeds with {report['ci']}; `n` is the number of seeds. "
        "R and the growth rates are per-hunter episode returns (sum over the 25 steps, mean over "
        "the hunters; the hunters share one reward, so the team sum is 3x). sigma is against "
        "MA-S's mean stable reward, the growth rates against MA-D's; k counts episodes from the "
        "change to the steady-state start (the paper does not state its unit for k). R, sigma, "
        "k and the growth rates average the seeds whose curve reached a steady state (the k "
        "column says how many); the final level (mean of the segment's last quarter, the "
        "level the steady-state band is drawn around) is defined for every seed, settled or "
        "not. The claims are judged on the paper's metrics; the final levels are given beside.",
        "",
    ]
    counts = [
        stat["n"]
        for table in report["tables"]
        for rows in table["teams"].values()
        for row in rows.values()
        for stat in row.values()
        if isinstance(stat, dict) and "n" in stat
    ]
    if any(1 < n < 5 for n in [*report["runs"].values(), *counts]):
        lines += [
            "Where an interval rests on fewer than 5 values (seeds, or the seeds that reached a "
            "steady state) the percentile bootstrap only resamples those few: its interval is "
            "narrower than the true uncertainty; read it as their spread.",
            "",
        ]
    if report["excluded"]:
        lines += ["Excluded runs (never averaged in):", ""]
        lines += [f"- `{e['run']}`: {e['problem']}" for e in report["excluded"]]
        lines.append("")
    for table in report["tables"]:
        for team in TEAMS:
            lines += [f"## Change {table['change']}, {team}", ""]
            paper = report["paper"].get(table["change"], {}) if team == "hunters" else {}
            lines += _table_md(table["teams"][team], paper)
            lines.append("")
            if team == "hunters":
                for claim in report["claims"]:
                    if claim["change"] == table["change"]:
                        lines.append(
                            f"- **{claim['claim']}**: {claim['verdict']} ({claim['evidence']})."
                        )
                lines.append("")
    detections = {
        label: [(e["seed"], e["detection"]) for e in runs if "detection" in e]
        for label, runs in report["per_run"].items()
    }
    detections = {k: v for k, v in detections.items() if v}
    if detections:
        first = report["tables"][0]["teams"]["hunters"] if report["tables"] else {}
        lines += [
            "## Change detection",
            "",
            "Alarms scored against the real changes: a change is detected by the first alarm "
            "within 5,000 episodes after it; every other alarm is a false one. R and k: the "
            "hunters after change 1, as in the tables above.",
            "",
            "| method | runs | changes detected | mean delay (episodes) | false alarms | R | k |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for label in [*detections, *(["ace-d"] if "ace-d" in first else [])]:
            row = first.get(label)
            r_k = (
                f"{_cell(row['R'], missing='not reached')} | {_cell(row['k'], 0, missing='not reached')}"
                if row
                else "n/a | n/a"
            )
            if label not in detections:  # told the schedule
                lines.append(f"| {label} | {row['n']} | all (told) | 0 | 0 | {r_k} |")
                continue
            items = [d for _, d in detections[label]]
            delays = [x for d in items for x in d["delays"]]
            total = sum(len(d["delays"]) + d["missed"] for d in items)
            mean_delay = f"{np.mean(delays):.0f}" if delays else "n/a"
            lines.append(
                f"| {label} | {len(items)} | {len(delays)}/{total} | {mean_delay} | "
                f"{sum(d['false_alarms'] for d in items)} | {r_k} |"
            )
        lines.append("")
        for label, items in detections.items():
            for seed, d in items:
                lines.append(
                    f"- `{label}` seed {seed}: delays {d['delays']} episodes, {d['missed']} "
                    f"missed, {d['false_alarms']} false alarm(s)"
                )
        lines.append("")
    if report.get("final_eval"):
        lines += [
            "## Final cross-play evaluation, hunters",
            "",
            "The hunters' return per episode after training, each team either the trained "
            "policy (T) or uniform random actions (R), hunters first: TR is the trained hunters "
            "against random prey, RT random hunters against the trained prey. In co-evolution R "
            "above measures the hunters against prey that learn too; TR and RT measure each "
            "team against a fixed opponent.",
            "",
            "| method | n | TT | TR | RT | RR |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for label, ev in report["final_eval"].items():
            cells = " | ".join(_cell(ev[p]) for p in ("TT", "TR", "RT", "RR"))
            lines.append(f"| {label} | {ev['n']} | {cells} |")
        lines.append("")
    aw = report.get("aw_modes")
    if aw:
        lines += [
            "## Adaptive Weighting modes (ACE-D)",
            "",
            "After change 1: the hunters' R and both teams' final levels (in co-evolution one "
            "team's return also rises when the other learns worse), and the final cross-play "
            "returns TR (trained hunters against random prey: the hunters' skill, higher is "
            "better) and RT (random hunters against the trained prey: the prey's skill, lower "
            f"is better). The package default is `{aw['default']}`.",
            "",
            "| mode | label | n | hunters R | hunters final level | prey final level | TR | RT |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for mode, row in aw["rows"].items():
            lines.append(
                f"| {mode} | {row['label']} | {row['n']} | "
                f"{_cell(row['hunters_R'], missing='not reached')} | {_cell(row['hunters_level'])} | "
                f"{_cell(row['prey_level'])} | {_cell(row['TR'])} | {_cell(row['RT'])} |"
            )
        names = {
            "hunters_R": "the hunters' R",
            "hunters_level": "the hunters' final level",
            "prey_level": "the prey's final level",
            "TR": "the hunters' skill (TR)",
            "RT": "the prey's skill (RT)",
        }
        best = "; ".join(f"{names[k]}: `{v}`" for k, v in aw["best"].items() if v)
        lines += ["", f"Best mode by {best}.", ""]
    if "beside" in report:
        b = report["beside"]
        lines += [f"## Beside: {b['label']} (`{b['runs_dir']}`)", ""]
        for table in b["tables"]:
            lines += [f"### Change {table['change']}, hunters", ""]
            lines += _table_md(table["teams"]["hunters"], {})
            lines.append("")
        common = sorted(set(report["runs"]) & set(b["runs"]))
        if common and report["tables"] and b["tables"]:
            main_rows = report["tables"][0]["teams"]["hunters"]
            other_rows = b["tables"][0]["teams"]["hunters"]
            lines += [
                f"### Side by side: hunters after change 1, {_tree_name(report)} vs {b['label']}",
                "",
                "| method | tree | n | R | final level | TR | RT |",
                "| --- | --- | --- | --- | --- | --- | --- |",
            ]
            for label in common:
                for name, rows, rep in (
                    (_tree_name(report), main_rows, report),
                    (b["label"], other_rows, b),
                ):
                    row = rows[label]
                    ev = rep.get("final_eval", {}).get(label, {})
                    tr, rt = ev.get("TR", {"mean": None}), ev.get("RT", {"mean": None})
                    lines.append(
                        f"| {label} | {name} | {row['n']} | "
                        f"{_cell(row['R'], missing='not reached')} | {_cell(row['level'])} | "
                        f"{_cell(tr)} | {_cell(rt)} |"
                    )
            lines.append("")
    lines += ["## Figures", ""]
    lines += [f"![{f.stem}]({f.name})" for f in figures]
    lines.append("")
    return "\n".join(lines)


def _curves(runs: list[RunRecord], team: str) -> tuple[np.ndarray, np.ndarray]:
    """The episodes and the seeds' ``team`` curves ``[seeds, points]``, cut to the shortest."""
    n = min(len(r.curve["episodes"]) for r in runs)
    return runs[0].curve["episodes"][:n], np.stack([r.curve[team][:n] for r in runs])


def plot_curves(runs_dir: str | Path, out: Path, report: dict[str, Any]) -> list[Path]:
    """Mean reward curve per method with a 95% band over seeds, changes and steady starts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, records = load_runs(runs_dir)
    usable = [r for r in records if r.usable]
    paths = []
    for team in TEAMS:
        fig, ax = plt.subplots(figsize=(9, 4.8))
        by_label: dict[str, list[RunRecord]] = defaultdict(list)
        for r in usable:
            by_label[r.label].append(r)
        for i, (label, runs) in enumerate(sorted(by_label.items())):
            color = f"C{i % 10}"
            x, ys = _curves(runs, team)
            mean = np.nanmean(ys, 0)
            ax.plot(x, mean, color=color, label=f"{label} (n={len(runs)})", lw=1.4)
            if len(runs) > 1:
                half = 1.96 * np.nanstd(ys, 0, ddof=1) / math.sqrt(len(runs))
                ax.fill_between(x, mean - half, mean + half, color=color, alpha=0.15, lw=0)
            starts = [
                c[team]["start"]
                for e in report["per_run"].get(label, [])
                for c in e["changes"]
                if c[team]["start"]
            ]
            if starts:
                s = float(np.mean(starts))
                ax.plot(
                    [s], [np.interp(s, x, mean)], marker="*", ms=13, color=color, mec="k", ls="none"
                )
        for change in sorted({c["episode"] for r in usable for c in r.summary.get("changes", [])}):
            ax.axvline(change, color="0.3", ls="--", lw=1)
        ax.set_xlabel("episodes")
        ax.set_ylabel(f"{team} return per episode (mean over the team)")
        ax.set_title(
            f"{report['preset']}: {team} (stars: mean steady-state start; dashed: changes)"
        )
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        path = out / f"curves_{team}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_beside(report: dict[str, Any], beside: dict[str, Any], out: Path) -> list[Path]:
    """Hunters' mean curves of the methods both trees hold: this tree solid, the other dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    common = sorted(set(report["runs"]) & set(beside["runs"]))
    if not common:
        return []
    trees = {}
    for name, rep in ((_tree_name(report), report), (beside["label"], beside)):
        _, records = load_runs(rep["runs_dir"])
        trees[name] = [r for r in records if r.usable and r.label in common]
    fig, ax = plt.subplots(figsize=(9, 4.8))
    for i, label in enumerate(common):
        for (name, records), ls in zip(trees.items(), ("-", "--"), strict=True):
            runs = [r for r in records if r.label == label]
            x, ys = _curves(runs, "hunters")
            ax.plot(
                x,
                np.nanmean(ys, 0),
                color=f"C{i % 10}",
                ls=ls,
                lw=1.4,
                label=f"{label}, {name} (n={len(runs)})",
            )
    for change in sorted(
        {c["episode"] for rs in trees.values() for r in rs for c in r.summary.get("changes", [])}
    ):
        ax.axvline(change, color="0.3", lw=1, ls=":")
    ax.set_xlabel("episodes")
    ax.set_ylabel("hunters return per episode (mean over the team)")
    ax.set_title(
        f"{report['preset']}: hunters, {_tree_name(report)} (solid) vs {beside['label']} (dashed)"
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "curves_hunters_beside.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
