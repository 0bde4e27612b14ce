"""A report as Markdown: the tables, the claims' verdicts, the premise and the figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ace_torchrl.experiments.report.runs import TEAMS

__all__ = ["cell", "effect_cell", "markdown"]


def _num(v: float | None, digits: int = 2, pct: bool = False) -> str:
    if v is None:
        return "n/a"
    return f"{100 * v:.1f}%" if pct else f"{v:.{digits}f}"


def cell(
    stat: dict[str, Any] | None, digits: int = 2, *, pct: bool = False, key: str = "mean"
) -> str:
    """``mean [low, high]`` (or the ``key`` estimate) of a statistics dict; n/a when empty."""
    if not stat or stat.get(key) is None:
        return "n/a"
    text = _num(stat[key], digits, pct)
    if stat.get("low") is not None and stat.get("high") is not None:
        text += f" [{_num(stat['low'], digits, pct)}, {_num(stat['high'], digits, pct)}]"
    return text


def _km(stat: dict[str, Any]) -> str:
    med = "not reached" if stat["median"] is None else f"{stat['median']:.0f}"
    lo = "?" if stat["low"] is None else f"{stat['low']:.0f}"
    hi = "inf" if stat["high"] is None else f"{stat['high']:.0f}"
    return f"{med} [{lo}, {hi}] ({stat['censored']}/{stat['n']} censored)"


def _k_rel(stat: dict[str, Any] | None) -> str:
    """``vs MA-S: k rel.``, with the seeds whose k is censored (a lower bound: never settled)."""
    text = cell(stat, pct=True)
    censored = {k: v for k, v in ((stat or {}).get("censored") or {}).items() if v}
    if censored:
        seeds = "; ".join(f"{k} {', '.join(map(str, v))}" for k, v in censored.items())
        text += f" (censored: {seeds})"
    return text


def _table(rows: dict[str, Any]) -> list[str]:
    lines = [
        "| method | n | final level | IQM | R (settled seeds) | settled | k: KM median [95%] | "
        "vs MA-D: level diff | vs MA-D: rel. | P(> MA-D) | vs MA-S: rel. (sigma) | "
        "vs MA-S: k rel. (< 0: sooner) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, row in rows.items():
        d, s = row.get("vs_ma-d", {}), row.get("vs_ma-s", {})
        lines.append(
            f"| {label} | {row['n']} | {cell(row['final_level'])} | "
            f"{cell(row['final_level_iqm'], key='iqm')} | {cell(row['R_settled'])} | "
            f"{row['settled']} | {_km(row['k_km'])} | {cell(d.get('final_level_diff'))} | "
            f"{cell(d.get('final_level_rel'), pct=True)} | "
            f"{cell(d.get('prob_of_improvement'), key='p')} | "
            f"{cell(s.get('final_level_rel'), 3)} | {_k_rel(s.get('k_rel'))} |"
        )
    return lines


def _paper_rows(paper: dict[str, Any]) -> list[str]:
    if not paper:
        return []
    lines = ["Paper (one run per cell): ", ""]
    lines += ["| method | R | sigma | trapped | k | reward growth | efficiency growth |"]
    lines += ["| --- | --- | --- | --- | --- | --- | --- |"]
    for label, p in paper.items():
        lines.append(
            f"| {label} | {p['R']} | {p['sigma']} | {'yes' if p['trapped'] else 'no'} | {p['k']} | "
            f"{p['rgr']}% | {p['egr']}% |"
        )
    return [*lines, ""]


def effect_cell(row: dict[str, Any], key: str) -> str:
    """A baselines row's ``key`` as ``mean [low, high] (effect)``; empty when absent."""
    return f"{cell(row[key])} ({row[f'{key}_effect']})" if key in row else ""


def _baseline_rows(base: dict[str, Any]) -> list[str]:
    """ES, AW and ACE-D against MA-D and the non-paper baselines (``report["baselines"]``)."""
    if not base.get("rows"):
        return []
    lines = [
        "## ES, AW and ACE-D against MA-D and the non-paper baselines",
        "",
        "Paired over seeds, `method - against`: both teams' final levels after each change, and"
        " after the last change the final cross-play against a random opponent (the hunters'"
        " return in TR, the prey's in RT). Higher is better for the team named. *helps* /"
        " *hurts*: the 95% interval excludes 0. Baselines run: "
        + (", ".join(f"`{b}`" for b in base["present"]) or "none")
        + ".",
        "",
        "| change | method | against | hunters level | prey level | TR hunters | RT prey | n |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in base["rows"]:
        h, p = effect_cell(row, "hunters_level"), effect_cell(row, "prey_level")
        lines.append(
            f"| {row['change']} | {row['method']} | {row['against']} | {h} | {p} | "
            f"{effect_cell(row, 'TR_hunters')} | {effect_cell(row, 'RT_prey')} | "
            f"{row['hunters_level'].get('n', 0)} |"
        )
    return [*lines, ""]


def _platform_lines(platforms: dict[str, Any] | None) -> list[str]:
    if not platforms:  # a report from before the field
        return []
    seen = "; ".join(f"{p['platform']}: {p['runs']} runs" for p in platforms["seen"])
    lines = [f"- Platforms: {seen}."]
    if platforms["mixed_seeds"]:
        seeds = ", ".join(str(s) for s in platforms["mixed_seeds"])
        lines.append(
            f"- **Not paired by platform:** seed(s) {seeds} ran on more than one platform, so "
            "their methods are not the same run up to the change (another CPU, thread "
            "count, device or a compiled update re-draws the outcome); their paired "
            "differences compare different runs."
        )
    return lines


def _seed_lines(seeds: dict[str, list[int]]) -> list[str]:
    """A bullet naming the methods whose seeds are not every method's: their paired
    differences use only the seeds both sides have (the tables' ``n``)."""
    every = set().union(*map(set, seeds.values())) if seeds else set()
    short = {label: sorted(every - set(s)) for label, s in sorted(seeds.items())}
    short = {label: missing for label, missing in short.items() if missing}
    if not short:
        return []
    listed = "; ".join(
        f"`{label}` lacks seed(s) {', '.join(map(str, missing))}"
        for label, missing in short.items()
    )
    return [
        f"- **Uneven seeds:** {listed}. A paired difference uses only the seeds both sides "
        "have (its `n`), so rows with different `n` describe different sets of runs."
    ]


def _pairing_lines(pairing: dict[str, Any] | None) -> list[str]:
    if not pairing or not pairing["pairs"]:  # a report from before the field, or no pair
        return []
    groups = "; ".join(", ".join(g) for g in pairing["groups"])
    bad = pairing["unpaired"]
    lines = [
        f"- Checked on the data: {pairing['pairs'] - len(bad)} of {pairing['pairs']} runs are "
        "identical to their seed's reference (training returns and evaluation curve) up to "
        f"the first change, among the methods that train alike until then ({groups})."
    ]
    if bad:
        listed = "; ".join(
            f"`{u['run']}` left `{u['against']}` at episode {u['episode']:,} (change at "
            f"{u['change']:,})"
            for u in bad
        )
        lines.append(
            f"- **Not the same run before the change:** {listed}. Their paired differences "
            "compare different runs (counted, not dropped); rerun them from scratch."
        )
    return lines


def markdown(report: dict[str, Any], figures: list[Path]) -> str:
    """The report's ``summary.md``."""
    runs = ", ".join(f"{k} x{v}" for k, v in sorted(report["runs"].items()))
    lines = [
        f"# Report: preset `{report['preset']}` ({report['backend']}, {report['reward']} reward)",
        "",
        f"Runs: {runs}. Every number is read from the **deterministic evaluation curve** "
        f"(both teams' trained policies, no exploration noise, every {report['protocol']['eval_every']} "
        f"episodes, {report['protocol']['eval_episodes']} episodes per point); training returns "
        "under noise appear only where labelled. Returns are per-hunter (prey) episode returns: "
        "the sum over the 25 steps, the mean over the team (the hunters share one reward, so the "
        "team sum is 3x).",
        "",
        "- **final level**: mean of the segment's last quarter, defined for every seed; the "
        "claims are judged on it. **R**: mean from the steady-state start, over the seeds that "
        "settled only (shown beside, never instead). **k**: episodes from the change to the "
        "steady-state start; a seed that never settles is right-censored at the segment's "
        "length (Kaplan-Meier, lifelines).",
        "- Relative columns are ratios of the seed means: **vs MA-D: rel.** is (level - "
        "level_MA-D) / |level_MA-D|, **vs MA-S: rel. (sigma)** (level - level_MA-S) / "
        "|level_MA-S|, **vs MA-S: k rel.** (k - k_MA-S) / k_MA-S, negative when the method "
        "settles sooner (the speed claim's (k_MA-S - k_ACE-D) / k_MA-S is ACE-D's cell "
        "negated); *censored* names the seeds, of the method or MA-S, whose k is a lower bound "
        "(they never settled).",
        "- Comparisons are **paired by seed**: seed s starts every method from the same networks "
        "and environment seeds, and is the same run up to the change for the methods that train "
        "alike until then (checked below; not `per`, whose sampler differs from the start); "
        "differences are per seed, bootstrapped paired. IQM and P(> MA-D) are rliable's.",
        f"- {report['ci']}.",
        f"- {report['ma_s']}",
        *_seed_lines(report.get("seeds", {})),
        *_platform_lines(report.get("platforms")),
        *_pairing_lines(report.get("pairing")),
        "",
    ]
    if any(1 < n < 5 for n in report["runs"].values()):
        lines += [
            "With fewer than 5 seeds a percentile bootstrap only resamples those few: read an "
            "interval as their spread, narrower than the true uncertainty.",
            "",
        ]
    if report["excluded"]:
        lines += ["Excluded runs (never averaged in):", ""]
        lines += [f"- `{e['run']}`: {e['problem']}" for e in report["excluded"]]
        lines.append("")
    lines += ["## Verdicts", "", "| change | claim | verdict | paired estimate [95%] | n | how |"]
    lines += ["| --- | --- | --- | --- | --- | --- |"]
    for c in report["claims"]:
        verdict = c["verdict"] + (f" ({c['reason']})" if c["reason"] else "")
        pct = c["key"] != "trapped"
        n = (c["stat"] or {}).get("n", 0)
        lines.append(
            f"| {c['change']} | {c['claim']} | {verdict} | {cell(c['stat'], 3, pct=pct)} | {n} | {c['evidence']} |"
        )
    lines.append("")
    for table in report["tables"]:
        for team in TEAMS:
            lines += [f"## Change {table['change']}, {team}", ""]
            lines += _table(table["teams"][team])
            lines.append("")
            if team == "hunters":
                lines += _paper_rows(report["paper"].get(table["change"], {}))
    lines += [
        "## The premise: settled before each change",
        "",
        "The paper assumes the agents are at a steady state when the environment changes. "
        "Per method: the seeds whose evaluation curve settled in the segment before the change, "
        "and that segment's final level.",
        "",
        "| method | before | hunters settled | hunters level | prey settled | prey level |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for label, items in report["premise"].items():
        changes = sorted({k.split("_")[2] for k in items})
        for c in changes:
            h, p = items[f"before_change_{c}_hunters"], items[f"before_change_{c}_prey"]
            lines.append(
                f"| {label} | change {c} | {h['settled']} | {cell(h['level'])} | "
                f"{p['settled']} | {cell(p['level'])} |"
            )
    lines.append("")
    shape = report.get("shape", {})
    if shape:
        lines += ["Shape of the mean evaluation curve (all runs):", ""]
        for team, s in shape.items():
            lines.append(
                f"- {team}: peak {s['peak_before_change']:.2f} at episode {s['peak_episode']:,}, "
                f"{s['at_change']:.2f} at the change, {s['final']:.2f} at the end; "
                f"{'a' if s['marked_decline_before_change'] else 'no'} marked decline before the "
                f"change (peak to change: {s['decline_before_change']:.0%} of its range before "
                "the change)."
            )
        lines.append("")
    if report.get("final_eval"):
        lines += [
            "## Final cross-play evaluation, hunters",
            "",
            "Each team either trained (T) or uniformly random (R), hunters first: TR measures the "
            "hunters against a fixed opponent, RT the prey (lower is better for the prey).",
            "",
            "| method | n | TT | TR | RT | RR |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for label, ev in report["final_eval"].items():
            cells = " | ".join(cell(ev[p]) for p in ("TT", "TR", "RT", "RR"))
            lines.append(f"| {label} | {ev['n']} | {cells} |")
        lines.append("")
    aw = report.get("aw_variants", {})
    if aw.get("rows"):
        d = aw["default"]
        lines += [
            "## Adaptive Weighting variants (ACE-D)",
            "",
            f"After change 1. The package default is mode `{d['mode']}`, rew_i `{d['rew_i']}`"
            " (the `ace-d` runs); each variant's final levels are paired over seeds against"
            " them, and so is the final cross-play against a random opponent: the hunters'"
            " return in TR (trained hunters, random prey) and the prey's in RT (random"
            " hunters, trained prey). TR and RT columns: the hunters' return.",
            "",
            "| label | mode | rew_i | n | hunters level | vs MA-D rel. | hunters vs default"
            " | prey level | prey vs default | TR | RT | TR hunters vs default"
            " | RT prey vs default |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for label, row in aw["rows"].items():
            lines.append(
                f"| {label} | {row['mode']} | {row['rew_i']} | {row['n']} | "
                f"{cell(row['hunters_level'])} | {cell(row['hunters_vs_ma-d'], pct=True)} | "
                f"{cell(row.get('hunters_vs_default'))} | {cell(row['prey_level'])} | "
                f"{cell(row.get('prey_vs_default'))} | {cell(row['TR'])} | {cell(row['RT'])} | "
                f"{cell(row.get('TR_vs_default'))} | {cell(row.get('RT_vs_default'))} |"
            )
        lines.append("")
    lines += _baseline_rows(report.get("baselines", {}))
    if "beside" in report:
        b = report["beside"]
        lines += [f"## Beside: {b['label']} (`{b['runs_dir']}`)", ""]
        for table in b["tables"]:
            lines += [f"### Change {table['change']}, hunters", ""]
            lines += _table(table["teams"]["hunters"])
            lines.append("")
    lines += ["## Figures", ""]
    lines += [f"![{f.stem}]({f.name})" for f in figures]
    lines.append("")
    return "\n".join(lines)
