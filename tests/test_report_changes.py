"""Reports over runs with two successive changes (the continuous settings, Tables 5-6): every
metric, comparison and claim per change, each change's segment its own."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from ace_torchrl.experiments.report import build_report, write_report
from ace_torchrl.experiments.report.index import build_index
from ace_torchrl.metrics import steady_state

EPISODES = 60_000
CHANGES = (10_000, 35_000)  # continuous_1's schedule
EP = np.arange(500, EPISODES + 1, 500)
PROTOCOL = {"reward": "shaped", "eval_every": 500, "eval_episodes": 500, "episodes": EPISODES}

# method: (level after change 1, level after change 2); tau 1000 everywhere. MA-D is trapped
# only at the second change, ACE-D beats MA-D by far only there.
LEVELS = {
    "ma-s": (30.0, 30.0),
    "ma-d": (28.0, 15.0),
    "ace-d": (29.0, 27.0),
    "es": (28.5, 24.0),
    "aw": (28.0, 16.0),
}


def curve(levels: tuple[float, float], seed: int, before: float = 10.0) -> np.ndarray:
    """Flat at ``before`` until change 1, then each segment settles (tau 1000) from the level
    it started at to its own level; the seed shifts the whole run (a paired effect)."""
    y = np.full(len(EP), before)
    start = before
    for c, (change, level) in enumerate(zip(CHANGES, levels, strict=True)):
        end = CHANGES[c + 1] if c + 1 < len(CHANGES) else EPISODES
        seg = (change < EP) & (end >= EP)
        y[seg] = level - (level - start) * np.exp(-(EP[seg] - change) / 1000.0)
        start = level
    rng = np.random.default_rng(seed)
    return y + seed + 0.05 * rng.standard_normal(len(EP))


def write_tree(root):
    for label, levels in LEVELS.items():
        for seed in range(4):
            d = root / label / f"seed{seed}"
            d.mkdir(parents=True)
            cfg = {"preset": "continuous_1", "method": label, "backend": "vmas", "seed": seed}
            (d / "config.json").write_text(json.dumps({**cfg, **PROTOCOL}))
            hunters = curve(levels, seed)
            phase = np.searchsorted(np.array(CHANGES), EP, side="left")
            with open(d / "metrics.csv", "w", newline="") as f:
                w = csv.writer(f)
                cols = ["episodes", "phase", "hunters_return", "prey_return"]
                w.writerow([*cols, "eval_TT_hunters", "eval_TT_prey"])
                for e, p, h in zip(EP, phase, hunters, strict=True):
                    w.writerow([int(e), int(p), h + 3.0, -h / 2, h, -h / 2])
            changes = [{"phase": i + 1, "episode": c} for i, c in enumerate(CHANGES)]
            (d / "summary.json").write_text(json.dumps({"episodes": EPISODES, "changes": changes}))
    return root


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    return build_report(write_tree(tmp_path_factory.mktemp("runs") / "continuous_1"))


def test_each_change_is_its_own_segment(report):
    segs = report["per_run"]["ma-d"][0]["segments"]
    assert [(s["change"], s["end"]) for s in segs] == [
        (0, 10_000),
        (10_000, 35_000),
        (35_000, EPISODES),
    ]
    direct = steady_state(EP, curve(LEVELS["ma-d"], 0), change=35_000, end=EPISODES)
    assert segs[2]["hunters"]["final_level"] == pytest.approx(direct.final_level)
    assert segs[2]["hunters"]["k"] == direct.k


def test_comparisons_and_claims_per_change(report):
    assert [t["change"] for t in report["tables"]] == [1, 2]
    for table, (aced, mad) in zip(report["tables"], ((29.0, 28.0), (27.0, 15.0)), strict=True):
        diff = table["teams"]["hunters"]["ace-d"]["vs_ma-d"]["final_level_diff"]
        assert diff["mean"] == pytest.approx(aced - mad, abs=0.05) and diff["n"] == 4
    verdicts = {(c["change"], c["key"]): c["verdict"] for c in report["claims"]}
    # change 1: MA-D is 7% below MA-S, ACE-D 3.6% above MA-D; change 2: -50% and +80%
    assert verdicts[(1, "trapped")] == "contradicted" and verdicts[(2, "trapped")] == "supported"
    assert verdicts[(1, "reward")] == "contradicted" and verdicts[(2, "reward")] == "supported"
    es = report["tables"][1]["teams"]["hunters"]["es"]["vs_ma-d"]["final_level_diff"]
    assert es["mean"] == pytest.approx(24.0 - 15.0, abs=0.05)


def test_premise_and_files_name_both_changes(report, tmp_path):
    assert {"before_change_1_hunters", "before_change_2_hunters"} <= set(report["premise"]["ma-d"])
    out = write_report(report, tmp_path / "reports" / "continuous_1")
    md = (out / "summary.md").read_text()
    assert "change 1" in md.lower() and "change 2" in md.lower()
    assert (out / "curves_hunters.png").stat().st_size > 0
    rows = [r for r in build_index(tmp_path / "reports")["rows"] if r["preset"] == "continuous_1"]
    assert sorted({r["change"] for r in rows}) == [1, 2]
    assert {r["verdict"] for r in rows if r["change"] == 2 and r["claim"] == "trapped"} == {
        "supported"
    }
