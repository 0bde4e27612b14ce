"""The report's numbers: per-run metrics on the evaluation curves, then per method and change
the paired comparisons, survival estimates, rliable aggregates and the claims' verdicts."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ace_torchrl.experiments.report.baselines import MIN_VERDICT_SEEDS, baselines, cross_play
from ace_torchrl.experiments.report.pairing import pairing
from ace_torchrl.experiments.report.paper import PAPER
from ace_torchrl.experiments.report.runs import TEAMS, RunRecord, load_runs, method_fields
from ace_torchrl.metrics import (
    iqm,
    kaplan_meier,
    match_detections,
    mean_ci,
    paired_difference,
    probability_of_improvement,
    steady_state,
)

__all__ = ["CLAIMS", "build_report"]

#: The paper's claims (DESIGN.md section 4), each judged per change on the hunters.
CLAIMS = {
    "trapped": "MA-D falls into a local optimum after a change (sigma <= -0.2 against MA-S)",
    "reward": "ACE-D's stable reward is at least 25% above MA-D's",
    "speed": "ACE-D reaches steady state at least 23% sooner than MA-S",
}
#: What MA-S is in these reports.
MA_S = (
    "MA-S is MADDPG retrained from scratch at each change in the new, static environment: "
    "fresh actors, critics, targets and Adam states, an empty buffer (updates wait for "
    "learning_starts transitions again), and its own full exploration schedule (the noise "
    "restarts at noise_sigma_init and anneals over the same number of steps as a fresh run's). "
    "Its k counts from the change."
)


def _run_metrics(r: RunRecord, **kw: Any) -> dict[str, Any]:
    """Per segment and team: the steady state on the evaluation curve (and, labelled, on the
    training returns); segment 0 is the premise (agents settled before the first change)."""
    entry: dict[str, Any] = {"seed": r.seed, "segments": []}
    for start, end in r.segments():
        seg: dict[str, Any] = {"change": start, "end": end}
        for team in TEAMS:
            seg[team] = steady_state(
                r.eval["episodes"], r.eval[team], change=start, end=end, **kw
            ).to_dict()
            seg[f"train_{team}"] = steady_state(
                r.train["episodes"], r.train[team], change=start, end=end, window=3
            ).to_dict()
        entry["segments"].append(seg)
    if r.summary.get("detections") or r.config.get("method") == "ace-d-auto":
        entry["detection"] = match_detections(
            r.summary.get("detections", []), r.changes, max_delay=5000
        )
    return entry


def _by_seed(entries: list[dict], seg: int, team: str, key: str) -> dict[int, Any]:
    return {e["seed"]: e["segments"][seg][team][key] for e in entries if len(e["segments"]) > seg}


def _verdict(stat: dict[str, Any], threshold: float, *, at_most: bool = False) -> dict[str, Any]:
    """Supported / contradicted / cannot be judged, from a paired interval and a threshold."""
    n, low, high = stat.get("n", 0), stat.get("low"), stat.get("high")
    if stat.get("mean") is None or n < 2 or low is None:
        why = f"{n} paired seed(s): no interval"
        if n >= 2:  # enough seeds: the relative statistic itself has no value or no interval
            why += " (the baseline's mean is 0, or the bootstrap's bounds are not finite)"
        return {"verdict": "cannot be judged", "reason": why}
    if n < MIN_VERDICT_SEEDS:
        why = (
            f"{n} paired seeds: a verdict needs at least {MIN_VERDICT_SEEDS}; with 3 or fewer the"
            " 95% interval is the seeds' range"
        )
        return {"verdict": "cannot be judged", "reason": why}
    base = stat.get("baseline") or {}
    b_low, b_high = base.get("low"), base.get("high")
    if b_low is not None and b_high is not None and b_low <= 0 <= b_high:
        why = (
            f"the baseline's level is not told from 0, its 95% interval [{b_low:.3f}, "
            f"{b_high:.3f}] holding 0: a ratio to it has no meaningful interval"
        )
        return {"verdict": "cannot be judged", "reason": why}
    if at_most:  # the claim is "value <= threshold"
        if high <= threshold:
            return {"verdict": "supported", "reason": ""}
        if low > threshold:
            return {"verdict": "contradicted", "reason": ""}
    else:
        if low >= threshold:
            return {"verdict": "supported", "reason": ""}
        if high < threshold:
            return {"verdict": "contradicted", "reason": ""}
    return {
        "verdict": "cannot be judged",
        "reason": f"the 95% interval [{low:.3f}, {high:.3f}] contains the threshold {threshold}",
    }


def _method_row(per_run: dict[str, list[dict]], label: str, seg: int, team: str) -> dict:
    entries = per_run[label]
    level = _by_seed(entries, seg, team, "final_level")
    settled = _by_seed(entries, seg, team, "settled")
    R = _by_seed(entries, seg, team, "stable_reward")
    k = _by_seed(entries, seg, team, "k")
    row: dict[str, Any] = {
        "n": len(level),
        "final_level": mean_ci(list(level.values())),
        "final_level_iqm": iqm(list(level.values())),
        "R_settled": mean_ci(list(R.values())),
        "settled": f"{sum(bool(v) for v in settled.values())}/{len(settled)}",
        "k_km": kaplan_meier(list(k.values()), [bool(settled[s]) for s in k]),
        "train_final_level": mean_ci(
            list(_by_seed(entries, seg, f"train_{team}", "final_level").values())
        ),
    }
    for base in ("ma-d", "ma-s"):
        if base in per_run and base != label:
            b_level = _by_seed(per_run[base], seg, team, "final_level")
            b_k = _by_seed(per_run[base], seg, team, "k")
            b_R = _by_seed(per_run[base], seg, team, "stable_reward")
            diff = paired_difference(level, b_level)
            paired = diff["seeds"]  # P(> base) on the same seeds as the paired difference
            k_rel = paired_difference(k, b_k, relative=True)
            b_settled = _by_seed(per_run[base], seg, team, "settled")
            k_rel["censored"] = {  # a censored k is a lower bound on the seed's time
                label: sorted(s for s in k_rel["seeds"] if not settled.get(s)),
                base: sorted(s for s in k_rel["seeds"] if not b_settled.get(s)),
            }
            row[f"vs_{base}"] = {
                "final_level_diff": diff,
                "final_level_rel": paired_difference(level, b_level, relative=True),
                "R_rel": paired_difference(R, b_R, relative=True),
                "k_rel": k_rel,
                "prob_of_improvement": probability_of_improvement(
                    [level[s] for s in paired], [b_level[s] for s in paired]
                ),
            }
    return row


def _claims(table: dict[str, Any], change: int) -> list[dict[str, Any]]:
    rows = table["teams"]["hunters"]
    out = []

    def claim(key: str, stat: dict | None, threshold: float, evidence: str, **kw: Any) -> None:
        if stat is None:
            v = {"verdict": "cannot be judged", "reason": "a method it needs has no runs"}
        else:
            v = _verdict(stat, threshold, **kw)
        out.append(
            {
                "change": change,
                "key": key,
                "claim": CLAIMS[key],
                **v,
                "evidence": evidence,
                "stat": stat,
            }
        )

    mad = rows.get("ma-d", {}).get("vs_ma-s", {})
    claim(
        "trapped",
        mad.get("final_level_rel"),
        -0.2,
        "sigma = (level_MA-D - level_MA-S) / |level_MA-S| on the final levels, paired over seeds",
        at_most=True,
    )
    aced = rows.get("ace-d", {})
    claim(
        "reward",
        aced.get("vs_ma-d", {}).get("final_level_rel"),
        0.25,
        "(level_ACE-D - level_MA-D) / |level_MA-D| on the final levels, paired over seeds",
    )
    k_rel = aced.get("vs_ma-s", {}).get("k_rel")
    faster = None
    if k_rel is not None:  # (k_MA-S - k_ACE-D) / k_MA-S = -(k_ACE-D - k_MA-S) / k_MA-S
        faster = dict(k_rel)
        for a, b in (("mean", "mean"), ("low", "high"), ("high", "low")):
            faster[a] = None if k_rel.get(b) is None else -k_rel[b]
    claim(
        "speed",
        faster,
        0.23,
        "(k_MA-S - k_ACE-D) / k_MA-S on the evaluation curves, paired over seeds; a seed that "
        "never settles counts with k = the segment's length (a lower bound: censored), so "
        "MA-S's censored seeds only allow 'supported' and ACE-D's only 'contradicted'",
    )
    if faster is not None:
        _censor_speed(out[-1], faster.get("censored") or {})
    return out


def _censor_speed(claim: dict[str, Any], censored: dict[str, list[int]]) -> None:
    """The speed verdict where a paired seed's k is censored (the segment's length, a lower
    bound on its time to settle). MA-S censored: the statistic is a lower bound on the true
    one, so it can support the claim but not contradict it; ACE-D censored: an upper bound,
    which can contradict it but not support it; both: neither."""
    ace, mas = censored.get("ace-d", []), censored.get("ma-s", [])
    bound_breaks = {"contradicted": mas, "supported": ace}.get(claim["verdict"])
    if bound_breaks:
        who = "MA-S" if claim["verdict"] == "contradicted" else "ACE-D"
        claim["verdict"] = "cannot be judged"
        claim["reason"] = (
            f"{who} never settled on seed(s) {bound_breaks}: its k there is only a lower "
            "bound, which leaves the claim open on that side"
        )


def _premise(per_run: dict[str, list[dict]], n_changes: int) -> dict[str, Any]:
    """Did each team reach a steady state before each change, and at what level?"""
    out: dict[str, Any] = {}
    for label, entries in sorted(per_run.items()):
        out[label] = {}
        for c in range(n_changes):
            for team in TEAMS:
                settled = _by_seed(entries, c, team, "settled")
                level = _by_seed(entries, c, team, "final_level")
                out[label][f"before_change_{c + 1}_{team}"] = {
                    "settled": f"{sum(bool(v) for v in settled.values())}/{len(settled)}",
                    "level": mean_ci(list(level.values())),
                    "seeds_not_settled": sorted(s for s, v in settled.items() if not v),
                }
    return out


def _shape(records: list[RunRecord]) -> dict[str, Any]:
    """The mean evaluation curve's shape per team over all runs before the first change."""
    out = {}
    first_change = min((r.changes[0] for r in records if r.changes), default=None)
    for team in TEAMS:
        n = min(len(r.eval["episodes"]) for r in records)
        x = records[0].eval["episodes"][:n]
        y = np.nanmean(np.stack([r.eval[team][:n] for r in records]), 0)
        pre = x <= (first_change or x[-1])
        if not pre.any():  # no evaluation before the first change: no shape to give
            continue
        i = int(np.nanargmax(np.where(pre, y, -np.inf)))
        peak, at_change = float(y[i]), float(y[pre][-1])
        span = float(np.nanmax(y[pre]) - np.nanmin(y[pre]))
        # the drop from the peak to the change, in the curve's range before the change (one
        # noisy step down is no decline; a steady fall is one)
        decline = (peak - at_change) / span if span > 0 else 0.0
        out[team] = {
            "peak_before_change": peak,
            "peak_episode": int(x[i]),
            "at_change": at_change,
            "final": float(y[-1]),
            "decline_before_change": decline,
            "marked_decline_before_change": bool(decline > 0.1),
        }
    return out


def _final_eval(by_label: dict[str, list[RunRecord]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for label, runs in sorted(by_label.items()):
        evals = [r.summary["final_eval"] for r in runs if r.summary.get("final_eval")]
        if evals:
            out[label] = {
                pair: mean_ci([e[pair]["hunters"] for e in evals if pair in e])
                for pair in ("TT", "TR", "RT", "RR")
            }
            out[label]["n"] = len(evals)
    return out


def _aw_variants(
    by_label: dict[str, list[RunRecord]],
    per_run: dict[str, list[dict]],
    tables: list,
    final_eval: dict,
) -> dict:
    """ACE-D's AW variants (mode, rew_i) side by side, after change 1, each paired over seeds
    against the ``ace-d`` runs (the package default): on both teams' final levels, and in the
    final cross-play against a fixed (random) opponent, where a gain of one team cannot come
    from a loss of the other: ``TR_vs_default`` (the hunters' return, trained hunters against
    random prey) and ``RT_vs_default`` (the prey's return, random hunters against trained prey).
    """
    from ace_torchrl.objectives import DEFAULT_AW_MODE, DEFAULT_AW_REWARD

    def versus_default(label: str, team: str) -> dict | None:
        if label == "ace-d" or "ace-d" not in per_run:
            return None
        level = _by_seed(per_run[label], 1, team, "final_level")
        return paired_difference(level, _by_seed(per_run["ace-d"], 1, team, "final_level"))

    def cross_play_versus_default(label: str, pair: str, team: str) -> dict | None:
        if label == "ace-d" or "ace-d" not in by_label:
            return None
        return paired_difference(
            cross_play(by_label[label], pair, team), cross_play(by_label["ace-d"], pair, team)
        )

    rows = {}
    for label, runs in sorted(by_label.items()):
        if not all(r.config.get("method") == "ace-d" for r in runs) or not tables:
            continue
        fields = method_fields(runs[0].config)  # what the runs read (their records' own)
        mode, reward = fields["aw_mode"], fields["aw_reward"]
        t = tables[0]["teams"]
        ev = final_eval.get(label, {})
        rows[label] = {
            "mode": mode,
            "rew_i": reward,
            "n": len(runs),
            "hunters_level": t["hunters"][label]["final_level"],
            "prey_level": t["prey"][label]["final_level"],
            "hunters_vs_ma-d": t["hunters"][label].get("vs_ma-d", {}).get("final_level_rel"),
            "hunters_vs_default": versus_default(label, "hunters"),
            "prey_vs_default": versus_default(label, "prey"),
            "TR": ev.get("TR", mean_ci([])),
            "RT": ev.get("RT", mean_ci([])),
            "TR_vs_default": cross_play_versus_default(label, "TR", "hunters"),
            "RT_vs_default": cross_play_versus_default(label, "RT", "prey"),
        }
    # the default the ace-d runs ran (what their records say), else this version's
    ran = rows.get("ace-d", {"mode": DEFAULT_AW_MODE, "rew_i": DEFAULT_AW_REWARD})
    return {"default": {"mode": ran["mode"], "rew_i": ran["rew_i"]}, "rows": rows}


def _platforms(records: list[RunRecord]) -> dict[str, Any]:
    """Which platforms (``summary.json``'s ``platforms``, each stretch of a run that a resume
    put on another, and the config's ``device`` and ``compile`` where not the defaults) the
    runs ran on, and the seeds whose methods ran on more than one: there a seed is not the
    same run up to the change."""
    seen: dict[str, dict[str, Any]] = {}
    by_seed: dict[int, set[str]] = defaultdict(set)
    for r in records:
        summary = r.summary or {}
        # each stretch of a run a resume put on another platform (summaries from before the
        # field give the one it ended on)
        stretches = summary.get("platforms") or (
            [summary["platform"]] if summary.get("platform") else []
        )
        # a run resumed from a checkpoint made before the stretches were kept has only those
        # from its resume on: the first is taken for the whole run, as the end's was before
        key = "; ".join(
            (f"from episode {p['from_episode']}: " if i else "")
            + f"{p['cpu']} ({p['cpu_capability']}), torch {p['torch']}, TorchRL "
            f"{p.get('torchrl', '?')}, {p['torch_threads']} thread(s)"
            for i, p in enumerate(stretches)
        )
        key = key or "not recorded"
        # another device or a compiled update changes the floats as another CPU does
        device = (r.config or {}).get("device", "cpu")
        key += (f", device {device}" if device != "cpu" else "") + (
            ", compiled" if (r.config or {}).get("compile") else ""
        )
        seen.setdefault(key, {"platform": key, "runs": 0})["runs"] += 1
        by_seed[r.seed].add(key)
    mixed = sorted(seed for seed, keys in by_seed.items() if len(keys) > 1)
    return {"seen": list(seen.values()), "mixed_seeds": mixed}


def build_report(runs_dir: str | Path, **steady_kwargs: Any) -> dict[str, Any]:
    """The whole report as a JSON-friendly dict (see :mod:`ace_torchrl.experiments.report`)."""
    preset, records = load_runs(runs_dir)
    usable = [r for r in records if r.usable]
    by_label: dict[str, list[RunRecord]] = defaultdict(list)
    for r in usable:
        by_label[r.label].append(r)
    per_run = {
        label: [_run_metrics(r, **steady_kwargs) for r in runs] for label, runs in by_label.items()
    }
    n_changes = max((len(r.changes) for r in usable), default=0)
    tables = []
    for c in range(1, n_changes + 1):
        table: dict[str, Any] = {"change": c, "teams": {}}
        for team in TEAMS:
            table["teams"][team] = {
                label: _method_row(per_run, label, c, team) for label in sorted(per_run)
            }
        table["claims"] = _claims(table, c)
        tables.append(table)
    final_eval = _final_eval(by_label)
    config = next((r.config for r in usable), {})
    return {
        "preset": preset,
        "backend": config.get("backend"),
        "reward": config.get("reward", "sparse (runs from before the reward field)"),
        "protocol": {
            "curve": "deterministic evaluation, both teams trained (TT), no noise",
            "eval_every": config.get("eval_every"),
            "eval_episodes": config.get("eval_episodes"),
            "steady_state": steady_kwargs or "defaults (ace_torchrl.metrics.steady_state.DEFAULTS)",
        },
        "ma_s": MA_S,
        "runs_dir": str(runs_dir),
        "runs": {label: len(v) for label, v in by_label.items()},
        "seeds": {label: sorted(r.seed for r in v) for label, v in by_label.items()},
        "excluded": [
            {"run": f"{r.label}/{r.path.name}", "problem": r.problem}
            for r in records
            if not r.usable
        ],
        "ci": "95% bootstrap intervals (scipy.stats.bootstrap, percentile, 10,000 resamples; "
        "paired over seeds for comparisons); IQM and probability of improvement from rliable "
        "(stratified bootstrap); k from lifelines' Kaplan-Meier with censoring. At 5 seeds a "
        "percentile bootstrap is too narrow: on normal data its '95%' interval holds the mean "
        "83% of the time (Student's t: 94%; benchmarks/bootstrap_coverage.py), so a verdict "
        "other than 'cannot be judged' is weaker evidence than 95%",
        "per_run": per_run,
        "tables": tables,
        "claims": [c for t in tables for c in t["claims"]],
        "premise": _premise(per_run, n_changes),
        "shape": _shape(usable) if usable else {},
        "final_eval": final_eval,
        "aw_variants": _aw_variants(by_label, per_run, tables, final_eval),
        "baselines": baselines(by_label, per_run, n_changes),
        "paper": PAPER.get(preset, {}),
        "platforms": _platforms(usable),
        "pairing": pairing(usable),
    }
