"""``reports/README.md``: each of the paper's claims by setting and change, in one table.

Reads the ``summary.json`` that ``ace-torchrl report`` wrote into ``REPORTS_DIR/<preset>/``
for every setting of the paper (:data:`~ace_torchrl.experiments.report.paper.PAPER`), and
puts the paper's value beside ours (the paired estimate with its 95% interval and n) and the
verdict. A setting without a report, or a change its report does not have, is listed as not
run: nothing is filled in. A change the report judges but the paper's table does not report
(Table 6 gives only continuous scenario 2's second change) gets its rows too, with the
paper's value marked as not reported.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ace_torchrl.experiments.report.build import CLAIMS
from ace_torchrl.experiments.report.fidelity import fidelity_markdown, fidelity_rows, read_report
from ace_torchrl.experiments.report.markdown import cell, effect_cell
from ace_torchrl.experiments.report.paper import PAPER

__all__ = ["SENTENCES", "build_index", "index_markdown", "write_index"]

#: The index's first line: ``write_index`` replaces only a README that starts with it.
TITLE = "# The paper's claims, setting by setting"

#: The paper's sentence each claim tests (the abstract's figures; section 4's definition).
SENTENCES = {
    "trapped": "If σ ≤ τ, it is considered to be trapped in local optimum (section 4; τ = -0.2)",
    "reward": "with more than 25% improvement in stable reward (abstract)",
    "speed": "and more than 23% improvement in training efficiency (abstract)",
}

#: What each setting is, in the paper's words (the tables the reports sit beside).
SETTINGS = {
    "ablation": "Table 3: the ablation (one change)",
    "obstacles": "Table 4, scenario 1: obstacles appear",
    "agents_bunker": "Table 4, scenario 2: a bunker hides agents",
    "compound": "Table 4, scenario 3: a compound change",
    "continuous_1": "Table 5: two successive changes",
    "continuous_2": "Table 6: two successive changes",
}


#: The paper's figure of each setting's reward curves, and its caption's subject.
FIGURES = {
    "ablation": ("Figure 4", "comparison of effects of ablation experiments"),
    "obstacles": ("Figure 6a", "the reward curve of Scenario 1"),
    "agents_bunker": ("Figure 6b", "the reward curve of Scenario 2"),
    "compound": ("Figure 6c", "the reward curve of Scenario 3"),
    "continuous_1": ("Figure 8", "continuous change scenario 1 reward curves"),
    "continuous_2": ("Figure 9", "continuous change scenario 2 reward curves"),
}


def _paper_value(preset: str, change: int, key: str) -> float | None:
    rows = PAPER.get(preset, {}).get(change, {})
    if key == "trapped":
        return rows.get("ma-d", {}).get("sigma")
    if key == "reward":
        rgr = rows.get("ace-d", {}).get("rgr")
        return None if rgr is None else rgr / 100
    k_mas, k_aced = rows.get("ma-s", {}).get("k"), rows.get("ace-d", {}).get("k")
    return None if not k_mas or k_aced is None else (k_mas - k_aced) / k_mas


def build_index(reports_dir: str | Path) -> dict[str, Any]:
    """One row per (setting, change, claim): the paper's value, ours, the verdict.

    Examples:
        >>> import tempfile
        >>> rows = build_index(tempfile.mkdtemp())["rows"]
        >>> rows[0]["preset"], rows[0]["claim"], rows[0]["verdict"]
        ('ablation', 'trapped', 'not run')
        >>> round(rows[0]["paper"], 3)
        -0.244
    """
    root = Path(reports_dir)
    out: list[dict[str, Any]] = []
    versus: list[dict[str, Any]] = []
    figures: dict[str, list[str]] = {}
    for preset, changes in PAPER.items():
        path = root / preset / "summary.json"
        report = read_report(path) if path.exists() else None
        if report is not None and report.get("preset") != preset:
            raise ValueError(
                f"{path} is a report of preset {report.get('preset')!r}, not {preset!r}"
            )
        versus += [
            {"preset": preset, **row} for row in (report or {}).get("baselines", {}).get("rows", [])
        ]
        figures[preset] = sorted(
            f"{preset}/{f.name}" for f in (root / preset).glob("curves_*.png") if report
        )
        claims = {(c["change"], c["key"]): c for c in (report or {}).get("claims", [])}
        recorded = len(list((root / preset / "runs").glob("*/seed*/summary.json")))
        missing = "no report"
        if report is None and recorded:  # ace-torchrl export-records: a sweep under way
            missing = f"no report yet: {recorded} finished runs recorded in `{preset}/runs/`"
        judged = {change for change, _ in claims}
        for change in sorted(set(changes) | judged):
            for key in CLAIMS:
                row = {
                    "preset": preset,
                    "change": change,
                    "claim": key,
                    "paper": _paper_value(preset, change, key),
                    "in_paper": change in changes,
                }
                found = claims.get((change, key))
                if found is None:
                    why = missing if report is None else "this change is not in the report"
                    row.update(verdict="not run", reason=why, ours=None)
                else:
                    row.update(verdict=found["verdict"], reason=found["reason"], ours=found["stat"])
                out.append(row)
    return {
        "reports_dir": str(root),
        "claims": CLAIMS,
        "sentences": SENTENCES,
        "rows": out,
        "versus": versus,
        "fidelity": fidelity_rows(root, list(PAPER)),
        "figures": figures,
    }


def _versus_markdown(index: dict[str, Any]) -> list[str]:
    """The table of ES, AW and ACE-D against MA-D and the baselines, then its plain words."""
    rows = index.get("versus", [])
    lines = [
        "## Where ES and AW help, and ACE-D against the non-paper baselines",
        "",
        "From each setting's report (its section *ES, AW and ACE-D against MA-D and the non-paper"
        " baselines*): paired over seeds, `method - against`, both teams' final levels after"
        " each change and, after the last change, the final cross-play against a random"
        " opponent (TR: the hunters' return, RT: the prey's). Higher is better for the team"
        " named; *helps* / *hurts*: the 95% interval excludes 0.",
        "",
    ]
    if not rows:
        return [*lines, "No setting has these runs yet.", ""]
    lines += [
        "| setting | change | method | against | hunters level | prey level | TR hunters | RT prey"
        " | n |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]

    for r in rows:
        lines.append(
            f"| `{r['preset']}` | {r['change']} | {r['method']} | {r['against']} | "
            f"{effect_cell(r, 'hunters_level')} | {effect_cell(r, 'prey_level')} | {effect_cell(r, 'TR_hunters')} | "
            f"{effect_cell(r, 'RT_prey')} | {r['hunters_level'].get('n', 0)} |"
        )
    lines += ["", "In short (written from the intervals above, not by hand):", ""]
    for preset in dict.fromkeys(r["preset"] for r in rows):
        for change in sorted({r["change"] for r in rows if r["preset"] == preset}):
            said = []
            for r in rows:
                if r["preset"] != preset or r["change"] != change:
                    continue
                name = {"es": "ES", "aw": "AW", "ace-d": "ACE-D"}.get(r["method"], r["method"])
                against = "MA-D" if r["against"] == "ma-d" else f"`{r['against']}`"
                words = f"hunters {r['hunters_level_effect']}, prey {r['prey_level_effect']}"
                if "TR_hunters" in r:
                    words += (
                        f"; against a random opponent: hunters {r['TR_hunters_effect']},"
                        f" prey {r['RT_prey_effect']}"
                    )
                said.append(f"{name} against {against}: {words}")
            lines.append(f"- `{preset}`, change {change}: " + "; ".join(said) + ".")
    return [*lines, ""]


def _figures_markdown(index: dict[str, Any]) -> list[str]:
    lines = ["## Figures", "", "| setting | the paper's | ours |", "| --- | --- | --- |"]
    for preset, (figure, subject) in FIGURES.items():
        ours = index.get("figures", {}).get(preset) or []
        shown = " ".join(f"![{p}]({p})" for p in ours) if ours else "not run"
        lines.append(f"| `{preset}` | {figure}: {subject} | {shown} |")
    return [*lines, ""]


def index_markdown(index: dict[str, Any]) -> str:
    """The table, then the paper's sentence each claim tests."""
    lines = [
        TITLE,
        "",
        "Written by `ace-torchrl report-index` from each setting's `summary.json` (see each"
        " setting's `summary.md` for its tables and figures). Ours: the paired difference over"
        " seeds on the evaluation curves, with its 95% bootstrap interval and the number of"
        " paired seeds; *not run*: no runs yet, nothing filled in; *not reported*: a change"
        " the paper's table has no row for, judged by our report all the same.",
        "",
        "| setting | change | claim | paper | ours [95%] | n | verdict |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in index["rows"]:
        pct = row["claim"] != "trapped"
        if not row.get("in_paper", True):
            paper = "not reported"
        elif row["paper"] is None:
            paper = "n/a"
        else:
            paper = cell({"mean": row["paper"]}, 3, pct=pct)
        ours = row["ours"]
        verdict = row["verdict"] + (f" ({row['reason']})" if row["reason"] else "")
        lines.append(
            f"| {SETTINGS.get(row['preset'], row['preset'])} (`{row['preset']}`) | "
            f"{row['change']} | {CLAIMS[row['claim']]} | {paper} | "
            f"{cell(ours, 3, pct=pct)} | {(ours or {}).get('n', 0)} | {verdict} |"
        )
    lines += ["", "## What each claim tests", ""]
    lines += [f'- {CLAIMS[k]}: "{s}"' for k, s in SENTENCES.items()]
    lines.append("")
    lines += _versus_markdown(index)
    lines += fidelity_markdown(index.get("fidelity", []))
    lines += _figures_markdown(index)
    return "\n".join(lines)


def _refuse_without_reports(root: Path) -> None:
    """A directory with no setting's report nor runs: a mistyped path, not an index to write."""
    if any(
        (root / p / "summary.json").exists()
        or any((root / p / "runs").glob("*/seed*/summary.json"))
        for p in PAPER
    ):
        return
    hint = (
        f"; {root / 'summary.json'} is one setting's report: name the directory above it"
        if (root / "summary.json").exists()
        else ""
    )
    raise ValueError(
        f"reports_dir: {root} holds no setting's report (no <setting>/summary.json nor "
        f"<setting>/runs/ for any of {', '.join(PAPER)}); nothing written{hint}. Write a "
        "setting's report with: ace-torchrl report RUNS_DIR --out REPORTS_DIR/<setting>"
    )


def write_index(reports_dir: str | Path) -> Path:
    """``REPORTS_DIR/README.md`` and ``REPORTS_DIR/index.json``; returns the README's path.

    Settings without a report are listed as not run; a directory with no setting's report
    nor recorded runs at all is refused (``ValueError`` naming ``reports_dir``).
    """
    root = Path(reports_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"reports_dir: {root} is not a directory")
    readme = root / "README.md"
    if readme.exists() and not readme.read_text().startswith(TITLE):
        raise ValueError(  # `report-index .` in a project would replace the project's README
            f"reports_dir: {readme} is not an index that ace-torchrl report-index wrote (it "
            f"does not start with {TITLE!r}); it is left alone: name the reports' directory"
        )
    _refuse_without_reports(root)
    index = build_index(root)
    (root / "index.json").write_text(json.dumps(index, indent=2))
    readme.write_text(index_markdown(index))
    return readme
