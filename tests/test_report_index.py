"""reports/README.md: the paper's claims by setting and change, from each setting's report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ace_torchrl.experiments.cli import main
from ace_torchrl.experiments.report.index import build_index, index_markdown
from ace_torchrl.experiments.report.paper import PAPER


def _report(root, preset, claims):
    (root / preset).mkdir(parents=True)
    (root / preset / "summary.json").write_text(json.dumps({"preset": preset, "claims": claims}))


def _claim(change, key, verdict, mean, n=5):
    stat = {"mean": mean, "low": mean - 0.1, "high": mean + 0.1, "n": n}
    return {"change": change, "key": key, "verdict": verdict, "reason": "", "stat": stat}


def test_every_setting_change_and_claim_has_a_row_and_unrun_ones_are_not_filled_in(tmp_path):
    _report(tmp_path, "ablation", [_claim(1, "trapped", "supported", -0.4)])
    rows = build_index(tmp_path)["rows"]
    expected = sum(len(changes) for changes in PAPER.values()) * 3
    assert len(rows) == expected
    first = rows[0]
    assert (first["preset"], first["change"], first["claim"]) == ("ablation", 1, "trapped")
    assert first["verdict"] == "supported" and first["ours"]["mean"] == -0.4
    assert first["paper"] == pytest.approx(-0.244)
    reward = rows[1]  # in the report's tree, but not among its claims
    assert reward["verdict"] == "not run" and reward["ours"] is None
    assert reward["paper"] == pytest.approx(0.25)
    speed = rows[2]  # (k_MA-S - k_ACE-D) / k_MA-S from Table 3's k
    assert speed["paper"] == pytest.approx((13 - 6) / 13)
    bunker = [r for r in rows if r["preset"] == "agents_bunker"]
    assert {r["verdict"] for r in bunker} == {"not run"}
    assert {r["reason"] for r in bunker} == {"no report"}
    assert [r["change"] for r in rows if r["preset"] == "continuous_1"] == [1, 1, 1, 2, 2, 2]


def test_a_setting_with_records_but_no_report_says_how_many_runs_are_recorded(tmp_path):
    for label, seed in (("ma-d", 0), ("ma-d", 1), ("es", 0)):
        run = tmp_path / "continuous_2" / "runs" / label / f"seed{seed}"
        run.mkdir(parents=True)
        (run / "summary.json").write_text("{}")
    (tmp_path / "continuous_2" / "runs" / "es" / "seed1").mkdir()  # unfinished: not counted
    rows = [r for r in build_index(tmp_path)["rows"] if r["preset"] == "continuous_2"]
    assert {r["verdict"] for r in rows} == {"not run"}
    assert {r["reason"] for r in rows} == {
        "no report yet: 3 finished runs recorded in `continuous_2/runs/`"
    }
    assert "3 finished runs recorded" in index_markdown(build_index(tmp_path))


def test_a_change_the_paper_does_not_report_is_listed_with_ours(tmp_path):
    """Table 6 reports only continuous scenario 2's second change; the report judges both."""
    assert list(PAPER["continuous_2"]) == [2]
    claims = [_claim(1, "reward", "contradicted", -0.186), _claim(2, "reward", "supported", 0.4)]
    _report(tmp_path, "continuous_2", claims)
    index = build_index(tmp_path)
    rows = [r for r in index["rows"] if r["preset"] == "continuous_2"]
    assert [(r["change"], r["claim"]) for r in rows] == [
        (c, k) for c in (1, 2) for k in ("trapped", "reward", "speed")
    ]
    first = {r["claim"]: r for r in rows if r["change"] == 1}
    assert not first["reward"]["in_paper"] and first["reward"]["paper"] is None
    assert first["reward"]["verdict"] == "contradicted"
    assert first["trapped"]["verdict"] == "not run"  # judged by nobody: nothing filled in
    second = {r["claim"]: r for r in rows if r["change"] == 2}
    assert second["reward"]["in_paper"] and second["reward"]["paper"] == pytest.approx(0.3079)
    line = next(
        s for s in index_markdown(index).splitlines() if "`continuous_2`) | 1 | ACE-D's" in s
    )
    assert "| not reported | -18.6% [-28.6%, -8.6%] | 5 | contradicted |" in line
    # a setting whose report judges no extra change keeps exactly the paper's changes
    assert [r["change"] for r in index["rows"] if r["preset"] == "ablation"] == [1, 1, 1]


def test_the_markdown_shows_paper_ours_n_and_verdict(tmp_path):
    _report(tmp_path, "ablation", [_claim(1, "reward", "cannot be judged", 0.198)])
    text = index_markdown(build_index(tmp_path))
    line = next(x for x in text.splitlines() if "`ablation`" in x and "25% above" in x)
    assert "| 25.0% | 19.8% [9.8%, 29.8%] | 5 | cannot be judged |" in line
    assert "more than 25% improvement in stable reward" in text


def test_a_report_of_another_preset_is_refused(tmp_path):
    (tmp_path / "obstacles").mkdir()
    (tmp_path / "obstacles" / "summary.json").write_text(json.dumps({"preset": "ablation"}))
    with pytest.raises(ValueError, match="preset 'ablation', not 'obstacles'"):
        build_index(tmp_path)


def test_cli_writes_the_readme_and_refuses_a_missing_directory(tmp_path, capsys):
    _report(tmp_path, "ablation", [_claim(1, "speed", "contradicted", -0.33)])
    assert main(["report-index", str(tmp_path)]) == 0
    assert "contradicted" in (tmp_path / "README.md").read_text()
    assert json.loads((tmp_path / "index.json").read_text())["rows"][2]["verdict"] == "contradicted"
    assert main(["report-index", str(tmp_path / "nope")]) == 2
    assert "reports_dir:" in capsys.readouterr().err


def test_a_readme_the_index_did_not_write_is_left_alone(tmp_path, capsys):
    """`ace-torchrl report-index .` in a project would have replaced the project's README."""
    (tmp_path / "README.md").write_text("# my project\n")
    assert main(["report-index", str(tmp_path)]) == 2
    assert "is not an index that ace-torchrl report-index wrote" in capsys.readouterr().err
    assert (tmp_path / "README.md").read_text() == "# my project\n"
    assert not (tmp_path / "index.json").exists()
    (tmp_path / "README.md").unlink()  # its own README is rewritten, again and again
    _report(tmp_path, "ablation", [_claim(1, "speed", "contradicted", -0.33)])
    assert main(["report-index", str(tmp_path)]) == 0
    assert main(["report-index", str(tmp_path)]) == 0


def test_a_directory_without_any_report_is_refused_and_left_empty(tmp_path, capsys):
    """A mistyped path (or one setting's report folder) wrote an index of nothing but "not run"."""
    assert main(["report-index", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"reports_dir: {tmp_path} holds no setting's report" in err
    assert "one setting's report" not in err
    assert list(tmp_path.iterdir()) == []
    _report(tmp_path, "ablation", [_claim(1, "speed", "contradicted", -0.33)])
    assert main(["report-index", str(tmp_path / "ablation")]) == 2
    assert "summary.json is one setting's report: name the directory above it" in (
        capsys.readouterr().err
    )
    runs = tmp_path / "other" / "obstacles" / "runs" / "ma-d" / "seed0"
    runs.mkdir(parents=True)  # a sweep under way, its finished runs exported: indexed
    (runs / "summary.json").write_text("{}")
    assert main(["report-index", str(tmp_path / "other")]) == 0
    assert "no report yet: 1 finished runs" in (tmp_path / "other" / "README.md").read_text()


@pytest.mark.parametrize(
    ("where", "content"),
    [
        ("ablation/summary.json", "[1]"),
        ("ablation/summary.json", '{"preset": "ablation", "claims": [{"x": 1}]}'),
        ("ablation/summary.json", "{not json"),
        ("ablation/mpe2/summary.json", "[]"),
    ],
)
def test_a_malformed_report_is_refused_naming_its_file(tmp_path, capsys, where, content):
    _report(tmp_path, "ablation", [_claim(1, "speed", "contradicted", -0.33)])
    path = tmp_path / where
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(content)
    assert main(["report-index", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "rebuild it with ace-torchrl report" in err


def test_the_baselines_table_and_its_plain_words_come_from_the_reports(tmp_path):
    stat = {"mean": 1.5, "low": 0.5, "high": 2.5, "n": 5}
    flat = {"mean": 0.1, "low": -0.4, "high": 0.6, "n": 5}
    row = {
        "change": 1,
        "method": "ace-d",
        "against": "reset-buffer",
        "hunters_level": stat,
        "hunters_level_effect": "helps",
        "prey_level": flat,
        "prey_level_effect": "no clear effect",
        "TR_hunters": flat,
        "TR_hunters_effect": "no clear effect",
        "RT_prey": flat,
        "RT_prey_effect": "no clear effect",
    }
    _report(tmp_path, "ablation", [])
    summary = json.loads((tmp_path / "ablation" / "summary.json").read_text())
    summary["baselines"] = {"present": ["reset-buffer"], "rows": [row]}
    (tmp_path / "ablation" / "summary.json").write_text(json.dumps(summary))
    (tmp_path / "ablation" / "curves_hunters.png").write_bytes(b"png")
    index = build_index(tmp_path)
    assert index["versus"][0]["preset"] == "ablation"
    text = index_markdown(index)
    assert "| `ablation` | 1 | ace-d | reset-buffer | 1.50 [0.50, 2.50] (helps) |" in text
    assert (
        "- `ablation`, change 1: ACE-D against `reset-buffer`: hunters helps, prey no clear"
        " effect; against a random opponent: hunters no clear effect, prey no clear effect."
    ) in text
    assert "| `ablation` | Figure 4: comparison of effects of ablation experiments |" in text
    assert "![ablation/curves_hunters.png](ablation/curves_hunters.png)" in text
    assert "| `obstacles` | Figure 6a: the reward curve of Scenario 1 | not run |" in text


def _backend_report(root, preset, backend, levels, where=None):
    """A report whose tables and per-run levels hold ``levels[label][seed]`` after change 1."""

    def stat(values):
        return {"mean": sum(values) / len(values), "low": min(values), "high": max(values)}

    teams = {}
    for team in ("hunters", "prey"):
        sign = 1 if team == "hunters" else -1
        cells = {
            lb: {"final_level": stat([sign * v for v in s.values()])} for lb, s in levels.items()
        }
        diffs = [sign * (levels["ace-d"][s] - levels["ma-d"][s]) for s in levels["ma-d"]]
        cells["ace-d"]["vs_ma-d"] = {"final_level_diff": stat(diffs)}
        teams[team] = cells
    per_run = {
        lb: [
            {
                "seed": s,
                "segments": [
                    {},
                    {
                        t: {"final_level": (1 if t == "hunters" else -1) * v}
                        for t in ("hunters", "prey")
                    },
                ],
            }
            for s, v in by_seed.items()
        ]
        for lb, by_seed in levels.items()
    }
    report = {
        "preset": preset,
        "backend": backend,
        "claims": [],
        "per_run": per_run,
        "tables": [{"change": 1, "teams": teams}],
    }
    path = root / preset / (where or "")
    path.mkdir(parents=True, exist_ok=True)
    (path / "summary.json").write_text(json.dumps(report))


def test_the_mpe2_fidelity_runs_are_set_beside_vmas_per_change(tmp_path):
    _backend_report(
        tmp_path, "agents_bunker", "vmas", {"ma-d": {0: 5.0, 1: 6.0}, "ace-d": {0: 7.0, 1: 5.5}}
    )
    assert build_index(tmp_path)["fidelity"] == []  # no mpe2 report yet
    _backend_report(
        tmp_path,
        "agents_bunker",
        "mpe",
        {"ma-d": {0: 4.0, 1: 4.0}, "ace-d": {0: 3.0, 1: 3.5}},
        "mpe2",
    )
    rows = build_index(tmp_path)["fidelity"]
    assert [(r["backend"], r["change"]) for r in rows] == [("vmas", 1), ("mpe2", 1)]
    assert rows[1]["hunters"]["per_seed"] == {0: -1.0, 1: -0.5}
    assert rows[1]["prey"]["per_seed"] == {0: 1.0, 1: 0.5}
    text = index_markdown(build_index(tmp_path))
    assert "| `agents_bunker` | 1 | mpe2 | 2 | 4.00 [4.00, 4.00] | 3.25 [3.00, 3.50] |" in text
    assert "-0.75 [-1.00, -0.50] (-1.00, -0.50)" in text
    assert "hunters vmas: ACE-D above, mpe2: ACE-D below;" in text


def test_a_seed_without_a_level_is_left_out_of_the_per_seed_differences(tmp_path):
    """As paired_difference leaves it out (an empty segment has no final level)."""
    levels = {"ma-d": {0: 4.0, 1: 4.0, 2: 6.0}, "ace-d": {0: 3.0, 1: 2.0, 2: 5.0}}
    _backend_report(tmp_path, "agents_bunker", "mpe", levels, "mpe2")
    path = tmp_path / "agents_bunker" / "mpe2" / "summary.json"
    report = json.loads(path.read_text())
    for label, seed in (("ma-d", 2), ("ace-d", 1)):
        for team in ("hunters", "prey"):
            report["per_run"][label][seed]["segments"][1][team]["final_level"] = None
    path.write_text(json.dumps(report))
    (row,) = build_index(tmp_path)["fidelity"]  # a TypeError before
    assert row["hunters"]["per_seed"] == {0: -1.0} and row["prey"]["per_seed"] == {0: 1.0}


def test_an_mpe2_report_of_another_setting_or_backend_is_refused(tmp_path):
    levels = {"ma-d": {0: 4.0}, "ace-d": {0: 3.0}}
    _backend_report(tmp_path, "compound", "vmas", levels, "mpe2")
    with pytest.raises(ValueError, match="backend 'vmas', not of 'compound' on mpe2"):
        build_index(tmp_path)


def _claim_table(text: str) -> list[str]:
    lines = text.splitlines()
    start = lines.index("| setting | change | claim | paper | ours [95%] | n | verdict |")
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
    return lines[start:end]


def test_the_readme_quotes_the_committed_claim_table():
    """README's Results quotes reports/README.md's table as `report-index` wrote it, and that
    table is what the committed reports give."""
    root = Path(__file__).resolve().parents[1]
    committed = _claim_table((root / "reports" / "README.md").read_text())
    assert _claim_table((root / "README.md").read_text()) == committed
    assert _claim_table(index_markdown(build_index(root / "reports"))) == committed


def test_a_beside_tree_of_another_setting_is_refused(tmp_path):
    """The ablation's mpe2 runs sit beside its VMAS ones in its summary.json (``--beside``):
    one of another preset was labelled as the ablation's in the fidelity table."""
    levels = {"ma-d": {0: 4.0}, "ace-d": {0: 3.0}}
    _backend_report(tmp_path, "agents_bunker", "mpe", levels)
    beside = json.loads((tmp_path / "agents_bunker" / "summary.json").read_text())
    _backend_report(tmp_path, "ablation", "vmas", levels)
    path = tmp_path / "ablation" / "summary.json"
    report = json.loads(path.read_text())
    path.write_text(json.dumps({**report, "beside": beside}))
    with pytest.raises(
        ValueError, match="beside tree is of preset 'agents_bunker', not 'ablation'"
    ):
        build_index(tmp_path)
    path.write_text(json.dumps({**report, "beside": {**beside, "preset": "ablation"}}))
    assert [r["backend"] for r in build_index(tmp_path)["fidelity"]] == ["vmas", "mpe2"]


def test_two_backends_without_a_difference_are_not_said_to_agree():
    from ace_torchrl.experiments.report.fidelity import fidelity_markdown

    def row(backend, diff):
        team = {"ma-d": None, "ace-d": None, "diff": diff, "per_seed": {}}
        return {
            "preset": "ablation",
            "change": 1,
            "backend": backend,
            "hunters": team,
            "prey": team,
        }

    text = "\n".join(fidelity_markdown([row("vmas", None), row("mpe2", None)]))
    assert "hunters vmas: n/a, mpe2: n/a;" in text and "same direction" not in text
    below = {"mean": -1.0, "low": -2.0, "high": 0.0}
    text = "\n".join(fidelity_markdown([row("vmas", below), row("mpe2", below)]))
    assert "hunters vmas: ACE-D below, mpe2: ACE-D below (the same direction)" in text
