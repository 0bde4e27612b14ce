"""Run records: finished runs exported without checkpoints, rebuilt into the same report, and
picked up by a sweep as finished."""

from __future__ import annotations

import json
import shutil

import pytest
from test_report import curve, write_run, write_tree

from ace_torchrl.experiments import ConfigError
from ace_torchrl.experiments.cli import main
from ace_torchrl.experiments.records import DIVERGED_FILE, RECORD_FILES, export_records
from ace_torchrl.experiments.report import build_report
from ace_torchrl.experiments.sweep import plan


@pytest.fixture
def tree(tmp_path):
    root = write_tree(tmp_path / "runs" / "ablation")
    (root / "ma-d" / "seed0" / "checkpoints").mkdir()
    (root / "ma-d" / "seed0" / "checkpoints" / "ckpt_00001000.pt").write_bytes(b"x" * 1000)
    write_run(root, "ma-d", 9, curve(0.0, 1.0, 0), summary=False)  # still running
    return root


def test_only_finished_runs_are_exported_and_only_their_records(tree, tmp_path):
    out = tmp_path / "records"
    done = export_records(tree, out)
    assert len(done.copied) == 12 and done.unfinished[0].startswith("ma-d/seed9 (partial")
    assert not (out / "ma-d" / "seed9").exists()
    for run in out.glob("*/seed*"):
        assert sorted(p.name for p in run.iterdir()) == sorted(RECORD_FILES)
        src = tree / run.parent.name / run.name
        for f in RECORD_FILES:
            assert (run / f).read_bytes() == (src / f).read_bytes()


def test_the_report_rebuilt_from_the_records_is_the_same(tree, tmp_path):
    out = tmp_path / "records"
    export_records(tree, out)
    shutil.rmtree(tree / "ma-d" / "seed9")  # the original's unfinished run, listed apart
    original, rebuilt = build_report(tree), build_report(out)
    for key in ("claims", "tables", "per_run", "seeds"):
        assert json.dumps(rebuilt[key], sort_keys=True) == json.dumps(original[key], sort_keys=True)


def test_a_sweep_over_copied_records_runs_only_the_rest(tree, tmp_path):
    out = tmp_path / "records"
    export_records(tree, out)
    fresh = tmp_path / "elsewhere"
    shutil.copytree(out, fresh / "ablation")
    protocol = {"episodes": 30_000, "eval_every": 500, "eval_episodes": 500, "reward": "shaped"}
    jobs = plan("ablation", "ma-d", "0-4", fresh, num_envs=10, **protocol)
    assert [j.action for j in jobs] == ["skip"] * 4 + ["train"]
    with pytest.raises(ConfigError, match="episodes: 30000 -> 60000"):  # not this sweep's runs
        plan("ablation", "ma-d", "0-4", fresh, num_envs=10, **{**protocol, "episodes": 60_000})


def test_exporting_twice_changes_nothing_and_a_rerun_is_refused(tree, tmp_path):
    out = tmp_path / "records"
    export_records(tree, out)
    again = export_records(tree, out)
    assert again.copied == [] and len(again.unchanged) == 12
    summary = tree / "ma-s" / "seed2" / "summary.json"
    summary.write_text(summary.read_text().replace("30000", "30000 "))  # a rerun's record
    before = (out / "ma-s" / "seed2" / "summary.json").read_bytes()
    with pytest.raises(ConfigError, match=r"ma-s/seed2 is already recorded.*--overwrite"):
        export_records(tree, out)
    assert (out / "ma-s" / "seed2" / "summary.json").read_bytes() == before  # nothing written
    assert export_records(tree, out, overwrite=True).copied == ["ma-s/seed2"]
    assert (out / "ma-s" / "seed2" / "summary.json").read_bytes() == summary.read_bytes()


def test_refusals_before_anything_is_written(tree, tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        export_records(tmp_path / "nope", tmp_path / "out")
    with pytest.raises(ConfigError, match="must lie outside each other"):
        export_records(tree, tree / "records")
    other = tmp_path / "other" / "ablation"
    write_run(other, "ma-d", 0, curve(22.0, 3000.0, 0), config={"reward": "sparse"})
    with pytest.raises(ConfigError, match=r"different protocols.*reward="):
        export_records(tree, other)
    assert sorted(p.name for p in other.iterdir()) == ["ma-d"]
    assert sorted(p.name for p in (other / "ma-d").iterdir()) == ["seed0"]


def test_cli_export_records(tree, tmp_path, capsys):
    out = tmp_path / "records"
    assert main(["export-records", str(tree), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "12 copied, 0 unchanged, 1 unfinished" in text and "unfinished: ma-d/seed9" in text
    assert main(["export-records", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err
    blocker = tmp_path / "file"  # a NotADirectoryError traceback, after the records were read
    blocker.write_text("")
    assert main(["export-records", str(tree), "--out", str(blocker / "sub")]) == 2
    assert f"out={str(blocker / 'sub')!r} cannot be a directory" in capsys.readouterr().err
    (tmp_path / "unrelated" / "folder").mkdir(parents=True)
    assert main(["export-records", str(tree), "--out", str(tmp_path / "unrelated")]) == 2
    assert "out: runs directory" in capsys.readouterr().err


def test_a_diverged_run_is_recorded_and_the_rebuilt_report_still_names_it(tree, tmp_path):
    """A run stopped on a NaN has no summary.json: its record (with diverged.json) is kept, so
    the report from the records lists the seed as diverged, as the original tree's does."""
    run = write_run(tree, "ace-d", 4, curve(29.0, 1000.0, 4), summary=False)
    (run / DIVERGED_FILE).write_text(
        json.dumps({"what": "loss_value became nan", "episode": 12000, "updates": 2900})
    )
    out = tmp_path / "records"
    done = export_records(tree, out)
    assert done.diverged == ["ace-d/seed4"] and "ace-d/seed4" in done.copied
    assert [u.split(" ")[0] for u in done.unfinished] == ["ma-d/seed9"]  # still running: not
    kept = sorted(p.name for p in (out / "ace-d" / "seed4").iterdir())
    assert kept == ["config.json", DIVERGED_FILE, "metrics.csv"]
    for root in (tree, out):
        (excluded,) = [e for e in build_report(root)["excluded"] if "ace-d/seed4" in e["run"]]
        assert excluded["problem"].startswith("diverged: loss_value became nan at episode 12000")
    assert export_records(tree, out).unchanged.count("ace-d/seed4") == 1
    # rerun to its end elsewhere: the finished record replaces the diverged one (--overwrite)
    (run / DIVERGED_FILE).unlink()
    (run / "summary.json").write_text(json.dumps({"episodes": 30_000, "changes": []}))
    with pytest.raises(ConfigError, match="ace-d/seed4 is already recorded"):
        export_records(tree, out)
    export_records(tree, out, overwrite=True)
    kept = sorted(p.name for p in (out / "ace-d" / "seed4").iterdir())
    assert kept == sorted(RECORD_FILES)


def test_a_link_or_a_file_in_out_is_refused_before_anything_is_written(tree, tmp_path):
    """A label folder in out that linked into runs_dir made --overwrite replace the source
    run's own records; a file where a folder goes failed midway, after earlier copies."""
    out = tmp_path / "records"
    out.mkdir()
    (out / "ma-d").symlink_to(tree / "ma-s", target_is_directory=True)
    source = (tree / "ma-s" / "seed0" / "metrics.csv").read_bytes()
    with pytest.raises(ConfigError, match=r"ma-d' is a link, or leads into runs_dir"):
        export_records(tree, out, overwrite=True)
    assert (tree / "ma-s" / "seed0" / "metrics.csv").read_bytes() == source
    (out / "ma-d").unlink()
    (out / "ma-s").write_text("")  # a file where ma-s's folder goes
    with pytest.raises(ConfigError, match=r"ma-s' is a file where ma-s/seed0's folder goes"):
        export_records(tree, out)
    assert sorted(p.name for p in out.iterdir()) == ["ma-s"]  # nothing was copied first


def test_a_cell_that_is_no_number_makes_its_run_corrupt_not_the_tree(tree, tmp_path, capsys):
    """float() of a cell ran outside the run's own checks: a NUL tail in one run's
    metrics.csv stopped export-records and report with a traceback."""
    with open(tree / "ma-d" / "seed9" / "metrics.csv", "ab") as f:  # the partial run's
        f.write(b"\0\0\0\0,1,2,3,4,5\n")
    done = export_records(tree, tmp_path / "records")
    assert "ma-d/seed0" in done.copied
    problem = next(e["problem"] for e in build_report(tree)["excluded"] if e["run"] == "ma-d/seed9")
    assert problem.startswith("corrupt: metrics.csv holds a value that is not a number")


def test_damaged_bytes_name_the_file_they_are_in(tree):
    """A summary.json that is not text was blamed on metrics.csv; a diverged.json that is
    not text lost the run's "diverged" listing; an empty episode cell crashed the report."""
    (tree / "ma-d" / "seed1" / "summary.json").write_bytes(b'{"episodes": \xff}')
    partial = tree / "ma-d" / "seed9"  # no summary.json: diverged, its record damaged
    (partial / "diverged.json").write_bytes(b"\xff\xfe")
    cut = tree / "ma-s" / "seed2" / "metrics.csv"
    head, *rows = cut.read_text().splitlines()
    cut.write_text("\n".join([head, *rows, "," * head.count(",")]) + "\n")
    problems = {e["run"]: e["problem"] for e in build_report(tree)["excluded"]}
    assert problems["ma-d/seed1"] == "corrupt: summary.json is not JSON"
    assert problems["ma-d/seed9"].startswith("diverged: ? at episode ?")
    assert problems["ma-s/seed2"] == "corrupt: metrics.csv has a row without its episode count"


def test_an_export_that_would_mix_method_options_in_a_label_is_refused(tree, tmp_path):
    """Records of ``ace-d`` with another ``aw_mode`` already in out: the export would put
    both under one folder, which a report pools as one method."""
    out = tmp_path / "records"
    export_records(tree, out)
    config = out / "ace-d" / "seed0" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "aw_mode": "one_plus"}))
    export_records(tree, out, overwrite=True)  # the record it replaces does not count
    assert json.loads(config.read_text()).get("aw_mode") is None
    shutil.copytree(out / "ace-d" / "seed0", out / "ace-d" / "seed9")  # a seed it keeps
    config = out / "ace-d" / "seed9" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "aw_mode": "one_plus"}))
    with pytest.raises(ConfigError, match=r"the seeds of 'ace-d' .* ran different methods"):
        export_records(tree, out, overwrite=True)
