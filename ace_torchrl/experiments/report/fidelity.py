"""VMAS against mpe2 in ``reports/README.md``: ACE-D against MA-D on both backends.

The fidelity runs put MA-D and ACE-D on mpe2 (the simulator the paper ran) beside a
setting's VMAS runs. An mpe2 report is ``REPORTS_DIR/<preset>/mpe2/summary.json`` (``ace-torchrl
report RUNS_MPE/<preset> --out reports/<preset>/mpe2``), or the tree reported beside the VMAS
one (``--beside``, as the ablation's). Per setting, change and backend: both methods' final
levels and ACE-D - MA-D paired over the backend's seeds, with its interval and each seed's
difference. A backend's seeds are its own runs: seed s on mpe2 is not seed s on VMAS.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ace_torchrl.experiments.report.markdown import cell

__all__ = ["fidelity_markdown", "fidelity_rows"]

TEAMS = ("hunters", "prey")


def read_report(path: Path) -> dict[str, Any]:
    """A report's ``summary.json`` (``ace-torchrl report``), or ``ValueError`` naming the file
    when it is not JSON, not an object, or its claims are not the report's."""
    try:
        report = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path} is not JSON ({err}): rebuild it with ace-torchrl report"
        ) from None
    claims = report.get("claims", []) if isinstance(report, dict) else None
    if not isinstance(claims, list) or any(
        not isinstance(c, dict) or not {"change", "key"} <= set(c) for c in claims
    ):
        raise ValueError(
            f"{path} is not a report's summary.json (an object whose claims each give their "
            "change and key): rebuild it with ace-torchrl report"
        )
    return report


def _mpe_report(root: Path, preset: str, main: dict[str, Any] | None) -> dict[str, Any] | None:
    path = root / preset / "mpe2" / "summary.json"
    if path.exists():
        report = read_report(path)
        if report.get("preset") != preset or report.get("backend") != "mpe":
            raise ValueError(
                f"{path} is a report of preset {report.get('preset')!r} on backend "
                f"{report.get('backend')!r}, not of {preset!r} on mpe2"
            )
        return report
    beside = (main or {}).get("beside")
    if not beside or beside.get("backend") != "mpe":
        return None
    if beside.get("preset") != preset:  # a --beside tree of another setting
        raise ValueError(
            f"{root / preset / 'summary.json'}'s beside tree is of preset "
            f"{beside.get('preset')!r}, not {preset!r}: rebuild it with ace-torchrl report"
        )
    return beside


def _rows(preset: str, backend: str, report: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    per_run = report.get("per_run", {})
    for table in report.get("tables", []):
        change, teams = table["change"], table["teams"]
        if not all("ma-d" in teams.get(t, {}) and "ace-d" in teams.get(t, {}) for t in TEAMS):
            continue
        row: dict[str, Any] = {"preset": preset, "change": change, "backend": backend}
        for team in TEAMS:
            levels = {
                label: {
                    e["seed"]: e["segments"][change][team]["final_level"]
                    for e in per_run.get(label, [])
                    if len(e["segments"]) > change
                }
                for label in ("ma-d", "ace-d")
            }
            # the seeds with a level on both sides, as paired_difference pairs them
            seeds = sorted(
                s
                for s in set(levels["ma-d"]) & set(levels["ace-d"])
                if levels["ma-d"][s] is not None and levels["ace-d"][s] is not None
            )
            row[team] = {
                "ma-d": teams[team]["ma-d"]["final_level"],
                "ace-d": teams[team]["ace-d"]["final_level"],
                "diff": teams[team]["ace-d"].get("vs_ma-d", {}).get("final_level_diff"),
                "per_seed": {s: levels["ace-d"][s] - levels["ma-d"][s] for s in seeds},
            }
        out.append(row)
    return out


def fidelity_rows(root: str | Path, presets: list[str]) -> list[dict[str, Any]]:
    """One row per setting with an mpe2 report, change and backend (VMAS first).

    Examples:
        >>> import tempfile
        >>> fidelity_rows(tempfile.mkdtemp(), ["ablation"])
        []
    """
    root = Path(root)
    out = []
    for preset in presets:
        path = root / preset / "summary.json"
        main = json.loads(path.read_text()) if path.exists() else None
        mpe = _mpe_report(root, preset, main)
        if mpe is None:
            continue
        vmas = _rows(preset, "vmas", main) if main and main.get("backend") == "vmas" else []
        ours = _rows(preset, "mpe2", mpe)
        for change in sorted({r["change"] for r in vmas + ours}):
            out += [r for r in vmas + ours if r["change"] == change]
    return out


def _direction(stat: dict[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "n/a"
    return "ACE-D above" if stat["mean"] > 0 else "ACE-D below" if stat["mean"] < 0 else "level"


def fidelity_markdown(rows: list[dict[str, Any]]) -> list[str]:
    """The VMAS-against-mpe2 section of ``reports/README.md``."""
    lines = [
        "## VMAS against mpe2",
        "",
        "The fidelity runs: MA-D and ACE-D on mpe2, the simulator the paper ran, beside the VMAS"
        " runs of the same setting. Final levels after each change (mean over seeds, 95%"
        " interval) and ACE-D - MA-D paired over the backend's own seeds, with each seed's"
        " difference; seed s on mpe2 is another run than seed s on VMAS.",
        "",
    ]
    if not rows:
        return [*lines, "No setting has mpe2 runs yet.", ""]
    lines += [
        "| setting | change | backend | n | hunters: MA-D | hunters: ACE-D | hunters: ACE-D - MA-D"
        " (per seed) | prey: MA-D | prey: ACE-D | prey: ACE-D - MA-D (per seed) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        cells = []
        for team in TEAMS:
            t = r[team]
            seeds = ", ".join(f"{d:+.2f}" for d in t["per_seed"].values())
            cells += [cell(t["ma-d"]), cell(t["ace-d"]), f"{cell(t['diff'])} ({seeds})"]
        n = len(r["hunters"]["per_seed"])
        lines.append(
            f"| `{r['preset']}` | {r['change']} | {r['backend']} | {n} | "
            + " | ".join(cells)
            + " |"
        )
    lines += ["", "In short (the sign of each mean difference; two mpe2 seeds judge nothing):", ""]
    keys = dict.fromkeys((r["preset"], r["change"]) for r in rows)
    for preset, change in keys:
        by = {r["backend"]: r for r in rows if (r["preset"], r["change"]) == (preset, change)}
        said = []
        for team in TEAMS:
            dirs = {b: _direction(r[team]["diff"]) for b, r in by.items()}
            agree = len(dirs) > 1 and len(set(dirs.values())) == 1 and "n/a" not in dirs.values()
            words = ", ".join(f"{b}: {d}" for b, d in dirs.items())
            said.append(
                f"{team} {words}" + (" (the same direction)" if agree else "")
                if len(dirs) > 1
                else f"{team} {words}"
            )
        lines.append(f"- `{preset}`, change {change}: " + "; ".join(said) + ".")
    return [*lines, ""]
