"""ES, AW and ACE-D against MA-D and against the baselines the paper does not run.

The obvious non-paper answers to "forget the old environment" are emptying the buffer at the
change (``reset-buffer``), re-initialising the networks (``reset-nets``) and prioritised replay
(``per``). Each comparison here is paired over seeds on both teams' final levels, per change,
and, after the last change, on the final cross-play against a random opponent (the hunters'
return in TR, the prey's in RT), where one team's gain cannot come from the other's loss.

:func:`effect` turns a paired interval into the plain words the reports' summaries use.
"""

from __future__ import annotations

from typing import Any

from ace_torchrl.experiments.report.runs import TEAMS, RunRecord
from ace_torchrl.metrics import paired_difference

__all__ = ["BASELINES", "COMPARED", "MIN_VERDICT_SEEDS", "baselines", "cross_play", "effect"]

#: The non-paper baselines, in the order the reports list them.
BASELINES = ("reset-buffer", "reset-nets", "per")
#: The methods compared with MA-D and with each baseline.
COMPARED = ("es", "aw", "ace-d")
#: The fewest paired seeds a verdict (or a helps/hurts) is given on. With 3 or fewer, every
#: resample that draws one seed's value throughout has probability >= 1/27 > 2.5%, so the 95%
#: percentile interval is the seeds' range: "supported" would only say that every seed lies
#: on one side.
MIN_VERDICT_SEEDS = 4


def effect(stat: dict[str, Any] | None) -> str:
    """``helps`` / ``hurts`` when the paired 95% interval excludes 0, else ``no clear effect``;
    on fewer than :data:`MIN_VERDICT_SEEDS` pairs, ``too few seeds`` (as a verdict is).

    Examples:
        >>> effect({"mean": 1.2, "low": 0.3, "high": 2.0, "n": 5})
        'helps'
        >>> effect({"mean": -0.1, "low": -0.4, "high": 0.2, "n": 5})
        'no clear effect'
        >>> effect({"mean": 1.2, "low": 0.3, "high": 2.0, "n": 2})  # the two seeds' range
        'too few seeds, n=2'
        >>> effect(None)
        'not run'
        >>> effect({"mean": None, "low": None, "high": None, "n": 0})  # both ran, no seed shared
        'no paired seeds'
    """
    if stat and stat.get("n") == 0:
        return "no paired seeds"
    if not stat or stat.get("mean") is None:
        return "not run"
    low, high = stat.get("low"), stat.get("high")
    if low is None or high is None:
        return f"no interval (n={stat.get('n', 0)})"
    if stat.get("n", 0) < MIN_VERDICT_SEEDS:
        return f"too few seeds, n={stat['n']}"
    if low > 0:
        return "helps"
    if high < 0:
        return "hurts"
    return "no clear effect"


def _levels(entries: list[dict], seg: int, team: str) -> dict[int, float]:
    return {
        e["seed"]: e["segments"][seg][team]["final_level"]
        for e in entries
        if len(e["segments"]) > seg
    }


def cross_play(runs: list[RunRecord], pair: str, team: str) -> dict[int, float]:
    """Seed -> ``team``'s return in the final cross-play ``pair`` (TT, TR, RT, RR)."""
    return {
        r.seed: r.summary["final_eval"][pair][team]
        for r in runs
        if pair in (r.summary or {}).get("final_eval", {})
    }


def baselines(
    by_label: dict[str, list[RunRecord]], per_run: dict[str, list[dict]], n_changes: int
) -> dict[str, Any]:
    """Per change: each of :data:`COMPARED` against MA-D and against each baseline present.

    A row holds the paired differences ``method - against`` of the hunters' and the prey's
    final levels (higher is better for that team) and, at the last change, of the final
    cross-play (``TR_hunters``, ``RT_prey``), each with its :func:`effect`.
    """
    against = [b for b in ("ma-d", *BASELINES) if b in per_run]
    rows = []
    for change in range(1, n_changes + 1):
        for method in (m for m in COMPARED if m in per_run):
            for base in against:
                row: dict[str, Any] = {"change": change, "method": method, "against": base}
                for team in TEAMS:
                    stat = paired_difference(
                        _levels(per_run[method], change, team), _levels(per_run[base], change, team)
                    )
                    row[f"{team}_level"] = stat
                    row[f"{team}_level_effect"] = effect(stat)
                if change == n_changes:
                    for pair, team in (("TR", "hunters"), ("RT", "prey")):
                        stat = paired_difference(
                            cross_play(by_label[method], pair, team),
                            cross_play(by_label[base], pair, team),
                        )
                        row[f"{pair}_{team}"] = stat
                        row[f"{pair}_{team}_effect"] = effect(stat)
                rows.append(row)
    return {"present": [b for b in BASELINES if b in per_run], "rows": rows}
