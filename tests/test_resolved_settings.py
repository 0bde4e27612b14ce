"""``config.json`` records the options a run's method read (``resolved_settings``), each
``None`` resolved: a later default changes neither what the record says ran nor, unseen,
what its resume or a sweep's rerun computes."""

from __future__ import annotations

import json

import pytest
from test_sweep import TINY, _interrupt_at

from ace_torchrl import objectives
from ace_torchrl.experiments import ConfigError, Run
from ace_torchrl.experiments.report.runs import method_fields
from ace_torchrl.experiments.sweep import plan


def test_a_run_records_what_its_method_read_and_is_held_to_it(tmp_path, monkeypatch):
    """config.json said ``aw_mode: null``: which mode ran was today's default, so a later
    default would have re-labelled the record, and a resume would have gone on in the new
    mode after the change."""
    (job,) = plan("ablation", "ace-d", "0", tmp_path, **TINY)
    _interrupt_at(job, 40)
    saved = json.loads((job.run_dir / "config.json").read_text())
    assert saved["aw_mode"] is None
    assert saved["resolved_settings"] == {
        "aw_mode": objectives.DEFAULT_AW_MODE,
        "aw_reward": objectives.DEFAULT_AW_REWARD,
        "aw_m": 100,
        "aw_stop": "steady",
        "es_min_window": TINY["batch_size"],
    }
    ran = objectives.DEFAULT_AW_MODE
    monkeypatch.setattr(objectives, "DEFAULT_AW_MODE", "one_plus")  # a later version's
    moved = rf"aw_mode: ran '{ran}', now read as 'one_plus'"
    with pytest.raises(ConfigError, match=rf"\({moved}\): a default changed.*the version that"):
        Run.resume(job.run_dir)
    with pytest.raises(ConfigError, match=rf"started with other options \({moved}\)"):
        plan("ablation", "ace-d", "0", tmp_path, **TINY)
    assert method_fields(saved)["aw_mode"] == ran  # a report reads what ran
    # the mode it ran, named, is this run's folder (a plan reads the record; the resume
    # itself reads config.json's null, and refuses as above)
    (again,) = plan("ablation", f"ace-d:aw_mode={ran}", "0", tmp_path, **TINY)
    assert (again.label, again.action) == ("ace-d", "resume")
    monkeypatch.undo()
    assert Run.resume(job.run_dir).run().summary["episodes"] == 60


def test_a_method_is_held_only_to_the_options_it_reads(tmp_path, monkeypatch):
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    _interrupt_at(job, 40)
    assert json.loads((job.run_dir / "config.json").read_text())["resolved_settings"] == {}
    monkeypatch.setattr(objectives, "DEFAULT_AW_MODE", "one_plus")
    (again,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    assert again.action == "resume"
    assert Run.resume(job.run_dir).run().summary["episodes"] == 60


def test_a_record_from_before_the_field_reads_as_before():
    saved = {"method": "ace-d", "aw_mode": None, "batch_size": 64}
    assert method_fields(saved)["aw_mode"] == objectives.DEFAULT_AW_MODE
