"""When did AW switch off in a recorded run, and when would each switch-off rule have done it?

Adaptive Weighting switches off once both teams' training-return curves have settled after a
change (``aw_stop="steady"``, :class:`ace_torchrl.metrics.OnlineSteadyState`). On 2026-12-24
that rule changed: its band had been scaled by the curve's level alone, not by the larger of
the level and the curve's span, with the tail's spread as its noise term instead of the
curve's point-to-point jitter, unlike the offline rule it claims to share. This script replays
both rules over a run's ``metrics.csv`` (the training returns of each batch, which is what the
runner feeds its detectors) and its ``summary.json``'s changes, and prints, per run:

- ``logged``: the episodes where ``aw_active`` went from 1 to 0 in the record;
- ``old``: where the rule from before 2026-12-24 switches AW off on this record's returns;
- ``current``: where today's ``OnlineSteadyState`` does.

A record made with a rule gives that rule's replay exactly (``replay_matches``: the rule
whose replay equals ``logged``), except for a switch-off in the batch a change fires in:
the record cannot show it (the batch's row is written after the change switched AW back
on), so such an episode is left out of the comparison. Replayed on a record made with the
other rule, the replay is that run's own only up to its first switch-off: from there the
run trains otherwise. So a record whose two replays disagree on the first switch-off after
a change was not the run today's code makes from that point (``same_run``: False).

    python benchmarks/aw_switch_off.py reports/continuous_2/runs/aw/seed* \\
        reports/continuous_2/runs/ace-d/seed*      # last line: one JSON object
"""

from __future__ import annotations

import argparse
import csv
import importlib
import itertools
import json
from pathlib import Path

import numpy as np

from ace_torchrl.metrics import OnlineSteadyState

_ss = importlib.import_module("ace_torchrl.metrics.steady_state")  # the module, not the function
TEAMS = ("hunters", "prey")


class OldRule(OnlineSteadyState):
    """``OnlineSteadyState.update`` as it was before 2026-12-24: the band scaled by the level
    of the last ``hold`` episodes alone, its noise term their spread."""

    def _judge(self, ep: np.ndarray, s: np.ndarray, recent: np.ndarray) -> tuple[float, float, str]:
        return _ss._settled(ep[recent], s[recent], self.tolerance, self.noise, self.max_noise)


def replay(rows: list[dict[str, str]], changes: list[int], rule: type) -> list[int]:
    """The episodes where ``rule`` switches AW off, fed ``rows`` as the runner feeds it: each
    batch's returns, then AW's stop check at its next update; a change (after its batch)
    switches AW on and resets the detectors."""
    detectors = {team: rule() for team in TEAMS}
    off, active = [], False
    for row in rows:
        episode = int(row["episodes"])
        for team, detector in detectors.items():
            value = row[f"{team}_return"]
            detector.update(episode, float(value) if value else float("nan"))
        if active and all(d.converged for d in detectors.values()):
            off.append(episode)
            active = False
        if episode in changes:
            active = True
            for detector in detectors.values():
                detector.reset(episode)
    return off


def first_per_change(off: list[int], changes: list[int], end: int) -> list[int | None]:
    """Each change's first switch-off (None: AW stayed on to the next change or the end)."""
    bounds = [*changes, end + 1]
    return [next((e for e in off if lo < e <= hi), None) for lo, hi in itertools.pairwise(bounds)]


def check_run(run_dir: Path) -> dict:
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "aw_active" not in rows[0]:
        raise SystemExit(f"{run_dir}: no aw_active column in metrics.csv (not an AW run?)")
    summary = json.loads((run_dir / "summary.json").read_text())
    changes = [int(c["episode"]) for c in summary["changes"]]
    logged = [
        int(r["episodes"])
        for prev, r in itertools.pairwise(rows)
        if prev["aw_active"] == "1" and r["aw_active"] == "0"
    ]
    old, current = replay(rows, changes, OldRule), replay(rows, changes, OnlineSteadyState)
    end = int(rows[-1]["episodes"])
    first_old, first_current = (first_per_change(x, changes, end) for x in (old, current))
    # a switch-off in a change's batch is undone by the change before the row is written
    matches = [
        name
        for name, off in (("old", old), ("current", current))
        if [e for e in off if e not in changes] == logged
    ]
    return {
        "run": str(run_dir),
        "changes": changes,
        "logged": logged,
        "old": old,
        "current": current,
        "replay_matches": matches,
        # the first change whose first switch-off the two rules place apart: the record is
        # today's run only up to there
        "same_run": first_old == first_current,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "runs", nargs="+", type=Path, help="run directories (metrics.csv, summary.json)"
    )
    parser.add_argument("--json", action="store_true", help="only the JSON line")
    args = parser.parse_args(argv)
    results = [check_run(run) for run in args.runs]
    if not args.json:
        for r in results:
            print(
                f"{r['run']}: changes {r['changes']}, logged {r['logged']}, old rule {r['old']}, "
                f"current rule {r['current']}, replay matches {r['replay_matches'] or 'neither'}"
            )
    print(
        json.dumps(
            {
                "runs": results,
                "n": len(results),
                "same_run": sum(r["same_run"] for r in results),
                "made_with_old_rule": sum("old" in r["replay_matches"] for r in results),
                "made_with_current_rule": sum("current" in r["replay_matches"] for r in results),
            }
        )
    )


if __name__ == "__main__":
    main()
