"""reports/README.md: the paper's claims by setting and change, from each setting's report."""

from __future__ import annotations

import json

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
