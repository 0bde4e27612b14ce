"""The committed reports that have their run records beside them (``reports/<setting>/runs/``,
``ace-torchrl export-records``) are what ``build_report`` makes of those records today: a
change to the report's code that moves a committed figure fails here until the report is
rebuilt (``ace-torchrl report reports/<setting>/runs --out reports/<setting>``). The
bootstraps are seeded, so the figures are exact with the pinned SciPy, NumPy and rliable."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ace_torchrl.experiments.report import build_report

REPORTS = Path(__file__).resolve().parents[1] / "reports"

#: A report with another tree beside it (``ace-torchrl report ... --beside DIR --beside-label
#: LABEL``): the tree's records, relative to the report, and its label.
BESIDE = {"ablation": ("mpe2/runs", "mpe2")}


@pytest.mark.parametrize(
    "setting",
    [  # ~20, ~25, ~20, ~10, ~65, ~90 and ~12 s
        "obstacles",
        pytest.param("compound", marks=pytest.mark.slow),
        pytest.param("agents_bunker", marks=pytest.mark.slow),
        pytest.param("agents_bunker/mpe2", marks=pytest.mark.slow),
        pytest.param("continuous_2", marks=pytest.mark.slow),
        pytest.param("ablation", marks=pytest.mark.slow),
        pytest.param("continuous_1/mpe2", marks=pytest.mark.slow),
    ],
)
def test_a_committed_report_is_what_its_records_give(setting, quick_bootstraps, monkeypatch):
    from ace_torchrl.metrics import aggregate

    for name, value in quick_bootstraps.items():  # the package's own resample counts
        monkeypatch.setattr(aggregate, name, value)
    runs = REPORTS / setting / "runs"
    rebuilt = json.loads(json.dumps(build_report(runs), default=str))
    committed = json.loads((REPORTS / setting / "summary.json").read_text())
    assert committed.pop("runs_dir") == f"reports/{setting}/runs"  # built from the records
    rebuilt.pop("runs_dir")  # the same directory, spelt absolutely here
    if setting in BESIDE:
        tree, label = BESIDE[setting]
        beside = json.loads(json.dumps(build_report(REPORTS / setting / tree), default=str))
        assert committed["beside"].pop("runs_dir") == f"reports/{setting}/{tree}"
        beside.pop("runs_dir")
        rebuilt["beside"] = {**beside, "label": label}
    differ = sorted(k for k in set(rebuilt) | set(committed) if rebuilt.get(k) != committed.get(k))
    assert not differ, f"reports/{setting}/summary.json differs from its records in {differ}"
