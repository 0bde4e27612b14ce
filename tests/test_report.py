"""Reports on tiny synthetic run trees: tables, CIs, claims, figures, refusals, exclusions."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from ace_torchrl.experiments import ConfigError
from ace_torchrl.experiments.cli import main
from ace_torchrl.experiments.report import build_report, write_report
from ace_torchrl.metrics import steady_state

EP = np.arange(500, 30_001, 500)
CHANGE = 10_000


def curve(level: float, tau: float, seed: int) -> np.ndarray:
    """Flat at 10 before the change, then settles to ``level`` with time constant ``tau``."""
    rng = np.random.default_rng(seed)
    y = np.where(
        EP <= CHANGE, 10.0, level - (level - 10.0) * np.exp(-np.maximum(EP - CHANGE, 0) / tau)
    )
    return y + 0.2 * rng.standard_normal(len(EP))


def write_run(
    root,
    label,
    seed,
    hunters,
    *,
    preset="ablation",
    backend="vmas",
    summary=True,
    detections=(),
    final_eval=None,
    config=None,
):
    d = root / label / f"seed{seed}"
    d.mkdir(parents=True)
    method = label.split("+")[0]
    (d / "config.json").write_text(
        json.dumps(
            {"preset": preset, "method": method, "backend": backend, "seed": seed, **(config or {})}
        )
    )
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episodes", "phase", "hunters_return", "prey_return"])
        for e, h in zip(EP, hunters, strict=True):
            w.writerow([int(e), int(e > CHANGE), h, -h / 2])
    if summary:
        (d / "summary.json").write_text(
            json.dumps(
                {
                    "episodes": 30_000,
                    "changes": [{"phase": 1, "episode": CHANGE}],
                    "detections": list(detections),
                    **({"final_eval": final_eval} if final_eval else {}),
                }
            )
        )
    return d


# method: (final level, settling time) -- ma-d lower and slow, ace-d higher and fast
TREE = {"ma-s": (30.0, 3000.0), "ma-d": (22.0, 3000.0), "ace-d": (29.0, 1000.0)}


@pytest.fixture
def tree(tmp_path):
    root = tmp_path / "ablation"
    for label, (level, tau) in TREE.items():
        for seed in range(3):
            write_run(root, label, seed, curve(level, tau, seed))
    write_run(root, "ace-d-auto", 0, curve(29.0, 1000.0, 0), detections=[10_500, 20_000])
    return root


def test_tables_match_the_metrics_and_carry_cis(tree):
    report = build_report(tree)
    assert report["preset"] == "ablation" and report["excluded"] == []
    assert report["runs"] == {"ace-d": 3, "ace-d-auto": 1, "ma-d": 3, "ma-s": 3}
    (table,) = report["tables"]
    rows = table["teams"]["hunters"]
    expected = {
        label: [steady_state(EP, curve(level, tau, s), change=CHANGE, end=30_000) for s in range(3)]
        for label, (level, tau) in TREE.items()
    }
    for label, states in expected.items():
        r = [s.stable_reward for s in states]
        assert all(s.reached for s in states)
        assert rows[label]["n"] == 3
        assert rows[label]["R"]["mean"] == pytest.approx(np.mean(r))
        assert rows[label]["R"]["low"] <= rows[label]["R"]["mean"] <= rows[label]["R"]["high"]
        assert rows[label]["k"]["mean"] == pytest.approx(np.mean([s.k for s in states]))
        assert rows[label]["level"]["mean"] == pytest.approx(np.mean([s.level for s in states]))
        assert rows[label]["level"]["mean"] == pytest.approx(
            TREE[label][0], abs=0.2
        )  # the curve's limit
    r_mas = np.mean([s.stable_reward for s in expected["ma-s"]])
    r_mad = rows["ma-d"]["R"]["mean"]
    assert rows["ma-s"]["sigma"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert rows["ma-d"]["sigma"]["mean"] == pytest.approx((r_mad - r_mas) / r_mas)
    assert rows["ma-d"]["trapped"] is True and rows["ace-d"]["trapped"] is False
    assert rows["ace-d"]["reward_growth_rate"]["mean"] == pytest.approx(
        (rows["ace-d"]["R"]["mean"] - r_mad) / r_mad, rel=1e-3
    )
    assert rows["ace-d"]["k"]["mean"] < rows["ma-s"]["k"]["mean"]
    assert rows["ace-d-auto"]["n"] == 1 and rows["ace-d-auto"]["R"]["low"] is None  # no CI
    assert "scipy.stats.bootstrap" in report["ci"]


def test_claims_are_judged_from_the_numbers(tree):
    verdicts = {c["claim"]: c["verdict"] for c in build_report(tree)["claims"]}
    assert verdicts == {
        "MA-D falls into a local optimum (sigma <= -0.2)": "supported",  # 22 vs 30
        "ACE-D's stable reward is at least 25% above MA-D's": "supported",  # 29 vs 22
        "ACE-D reaches steady state at least 23% sooner than MA-S": "supported",  # tau 1000 vs 3000
    }


def test_claims_that_do_not_hold_say_so(tmp_path):
    root = tmp_path / "ablation"
    for seed in range(2):
        write_run(root, "ma-s", seed, curve(30.0, 1000.0, seed))
        write_run(root, "ma-d", seed, curve(29.0, 1000.0, seed))
        write_run(root, "ace-d", seed, curve(29.5, 3000.0, seed))
    verdicts = [c["verdict"] for c in build_report(root)["claims"]]
    assert verdicts == ["not supported"] * 3


def test_not_reached_and_missing_baselines_are_not_invented(tmp_path):
    root = tmp_path / "ablation"
    rng = np.random.default_rng(0)
    write_run(root, "ace-d", 0, 20.0 + 15.0 * rng.standard_normal(len(EP)))  # pure noise
    report = build_report(root)
    row = report["tables"][0]["teams"]["hunters"]["ace-d"]
    assert row["R"]["mean"] is None and row["k"]["mean"] is None and row["k_reached"] == "0/1"
    assert row["sigma"]["mean"] is None and row["trapped"] is None  # no MA-S to compare with
    assert row["level"]["mean"] == pytest.approx(20.0, abs=1.5)  # defined without a steady state
    assert {c["verdict"] for c in report["claims"]} == {"cannot be judged"}
    out = write_report(report, tmp_path / "out")
    assert "not reached (0/1 reached)" in (out / "summary.md").read_text()


def test_files_written_pngs_and_markdown(tree, tmp_path):
    out = write_report(build_report(tree), tmp_path / "out")
    assert json.loads((out / "summary.json").read_text())["preset"] == "ablation"
    for team in ("hunters", "prey"):
        png = (out / f"curves_{team}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    md = (out / "summary.md").read_text()
    assert "## Change 1, hunters" in md and "| ma-d | 3 |" in md
    assert "rests on fewer than 5 values (seeds, or the seeds that" in md  # n = 3 here
    assert "29.56, -0.055, no, 6, 25.0%, 14.3%" in md  # the paper's ACE-D row beside ours
    assert "- **MA-D falls into a local optimum (sigma <= -0.2)**: supported" in md
    assert "; on the final levels: -0.26" in md  # 22 vs 30, beside the verdict
    assert "`ace-d-auto` seed 0: delays [500] episodes, 0 missed, 1 false alarm(s)" in md
    assert "| ace-d-auto | 1 | 1/1 | 500 | 1 |" in md and "| ace-d | 3 | all (told) | 0 | 0 |" in md
    assert "![curves_hunters](curves_hunters.png)" in md


def test_beside_tree_is_reported_beside(tree, tmp_path):
    other = tmp_path / "mpe" / "ablation"
    write_run(other, "ma-d", 0, curve(22.0, 3000.0, 5), backend="mpe")
    beside = build_report(other)
    beside["label"] = "MPE"
    md = (
        write_report(build_report(tree), tmp_path / "out", beside=beside) / "summary.md"
    ).read_text()
    assert "## Beside: MPE" in md and md.count("| ma-d | 1 |") == 1
    assert "### Side by side: hunters after change 1, VMAS vs MPE" in md
    assert "| ma-d | VMAS | 3 |" in md and "| ma-d | MPE | 1 |" in md
    assert "| ace-d | MPE |" not in md  # only the methods both trees hold
    png = (tmp_path / "out" / "curves_hunters_beside.png").read_bytes()
    assert png[:4] == b"\x89PNG" and "![curves_hunters_beside](curves_hunters_beside.png)" in md


def test_partial_and_corrupt_runs_are_listed_never_averaged(tree):
    write_run(tree, "ma-d", 7, curve(100.0, 10.0, 7), summary=False)  # partial
    bad = write_run(tree, "ma-d", 8, curve(100.0, 10.0, 8))
    (bad / "metrics.csv").write_text("episodes,phase\n500,0\n")  # corrupt
    worse = write_run(tree, "ma-d", 9, curve(100.0, 10.0, 9))
    (worse / "config.json").write_text("{not json")
    report = build_report(tree)
    assert report["runs"]["ma-d"] == 3
    problems = {e["run"]: e["problem"] for e in report["excluded"]}
    assert problems["ma-d/seed7"].startswith("partial: no summary.json (30000 episodes so far)")
    assert problems["ma-d/seed8"] == "corrupt: metrics.csv lacks episodes/returns"
    assert problems["ma-d/seed9"].startswith("corrupt: config.json is not JSON")
    assert report["tables"][0]["teams"]["hunters"]["ma-d"]["R"]["mean"] < 25  # not 100


def test_refusals(tmp_path, tree):
    with pytest.raises(ConfigError, match="does not exist"):
        build_report(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="holds no runs"):
        build_report(tmp_path / "empty")
    write_run(tree, "ma-d", 5, curve(22.0, 3000.0, 5), preset="obstacles")
    with pytest.raises(ConfigError, match=r"several presets are mixed .*ma-d/seed5: obstacles"):
        build_report(tree)


def test_mixed_backends_are_refused(tree):
    write_run(tree, "ma-d", 5, curve(22.0, 3000.0, 5), backend="mpe")
    with pytest.raises(ConfigError, match=r"several backends are mixed .*--beside"):
        build_report(tree)


def test_cli_report_exit_codes(tree, tmp_path, capsys):
    assert main(["report", str(tree), "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "change 1: MA-D falls into a local optimum (sigma <= -0.2): supported" in out
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_the_papers_numbers_are_transcribed_consistently():
    from ace_torchrl.experiments.report import PAPER

    # the paper's own (see PAPER)
    printed_inconsistency = {("ablation", 1, "es", "rgr"), ("continuous_2", 2, "ace-d", "sigma")}
    checked = 0
    for preset, changes in PAPER.items():
        for change, rows in changes.items():
            r_mas, r_mad, k_mad = rows["ma-s"]["R"], rows["ma-d"]["R"], rows["ma-d"]["k"]
            for label, row in rows.items():
                derived = {
                    "sigma": (row["R"] - r_mas) / r_mas,
                    "rgr": 100 * (row["R"] - r_mad) / r_mad,
                    "egr": 100 * (k_mad - row["k"]) / k_mad,
                }
                for key, value in derived.items():
                    if (preset, change, label, key) in printed_inconsistency:
                        assert row[key] != pytest.approx(value, abs=0.0015 if key == "sigma" else 1)
                        continue
                    tol = 0.0015 if key == "sigma" else 0.06
                    assert row[key] == pytest.approx(value, abs=tol), (preset, change, label, key)
                    checked += 1
                assert row["trapped"] == (row["sigma"] <= -0.2)
    assert checked == 3 * 23 - 2  # 23 rows in Tables 3-6 (Table 6 "Original" aside)


def test_final_cross_play_table(tmp_path):
    root = tmp_path / "ablation"
    for seed, tr in enumerate((30.0, 34.0, 32.0)):
        ev = {
            p: {"hunters": v, "prey": -v}
            for p, v in zip(("TT", "TR", "RT", "RR"), (20.0, tr, 2.0, 5.0), strict=True)
        }
        write_run(root, "ace-d", seed, curve(29.0, 1000.0, seed), final_eval=ev)
    write_run(root, "ma-d", 0, curve(22.0, 3000.0, 0))  # no final_eval: left out of the table
    report = build_report(root)
    ev = report["final_eval"]
    assert set(ev) == {"ace-d"} and ev["ace-d"]["n"] == 3
    assert ev["ace-d"]["TR"]["mean"] == pytest.approx(32.0)
    assert ev["ace-d"]["TR"]["low"] < 32.0 < ev["ace-d"]["TR"]["high"]
    md = (write_report(report, tmp_path / "out") / "summary.md").read_text()
    assert "## Final cross-play evaluation, hunters" in md
    assert "| ace-d | 3 | 20.00 [20.00, 20.00] | 32.00 [" in md


def test_aw_modes_compared_and_the_best_named(tmp_path):
    root = tmp_path / "ablation"
    # (label, aw_mode in config, hunters' level, TR, RT): "paper" wins the hunters' return,
    # "one_plus" (the default, unset in config) the cross-play skill of both teams
    modes = [("ace-d", None, 25.0, 33.0, 3.0), ("ace-d-paper", "paper", 28.0, 30.0, 8.0)]
    for label, mode, level, tr, rt in modes:
        for seed in range(2):
            ev = {
                p: {"hunters": v}
                for p, v in zip(("TT", "TR", "RT", "RR"), (0, tr, rt, 0), strict=True)
            }
            write_run(
                root,
                label,
                seed,
                curve(level, 1000.0, seed),
                final_eval=ev,
                config={"method": "ace-d", "aw_mode": mode},
            )
    write_run(root, "ma-d", 0, curve(22.0, 3000.0, 0))  # not ACE-D: not in the comparison
    aw = build_report(root)["aw_modes"]
    assert aw["default"] == "one_plus" and set(aw["rows"]) == {"one_plus", "paper"}
    assert aw["rows"]["paper"]["label"] == "ace-d-paper" and aw["rows"]["paper"]["n"] == 2
    assert aw["rows"]["paper"]["hunters_level"]["mean"] == pytest.approx(28.0, abs=0.2)
    assert aw["best"] == {
        "hunters_R": "paper",
        "hunters_level": "paper",
        "prey_level": "one_plus",
        "TR": "one_plus",
        "RT": "one_plus",
    }
    md = (write_report(build_report(root), tmp_path / "out") / "summary.md").read_text()
    assert "## Adaptive Weighting modes (ACE-D)" in md and "| paper | ace-d-paper | 2 |" in md
    assert "the prey's skill (RT): `one_plus`" in md


def test_one_aw_mode_gives_no_comparison(tree):
    assert build_report(tree)["aw_modes"] is None


def test_small_n_warning_counts_the_seeds_that_reached(tmp_path):
    root = tmp_path / "ablation"
    for seed in range(5):
        write_run(root, "ma-d", seed, curve(22.0, 3000.0, seed))
    md = (write_report(build_report(root), tmp_path / "a") / "summary.md").read_text()
    assert "rests on fewer than 5 values" not in md  # 5 seeds, all reached
    ramp = 10.0 + 0.001 * np.maximum(EP - CHANGE, 0)  # still climbing at the end: "trend"
    for seed in range(5):  # 5 seeds, only 2 of which settle: R's interval rests on 2 values
        write_run(root, "ace-d", seed, curve(29.0, 1000.0, seed) if seed < 2 else ramp)
    report = build_report(root)
    assert report["tables"][0]["teams"]["hunters"]["ace-d"]["R"]["n"] == 2
    md = (write_report(report, tmp_path / "b") / "summary.md").read_text()
    assert "rests on fewer than 5 values" in md
