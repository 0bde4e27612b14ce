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
    # the mode it ran, named, finds this run's folder; its resume reads config.json's null,
    # so the plan refuses it as the resume would (it planned a resume that then failed)
    with pytest.raises(ConfigError, match=rf"\({moved}\): a default changed.*the version that"):
        plan("ablation", f"ace-d:aw_mode={ran}", "0", tmp_path, **TINY)
    monkeypatch.undo()
    summary = Run.resume(job.run_dir).run().summary
    assert summary["episodes"] == 60
    # finished, its resume computes nothing: handed back, whatever the default now is
    monkeypatch.setattr(objectives, "DEFAULT_AW_MODE", "one_plus")
    assert Run.resume(job.run_dir).run().summary == summary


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
    # a method this process does not know (a plugin's, not imported): the options its record
    # does not name are resolved as in a record from before, so the two seeds compare alike
    plugin = {"method": "my-ace", "aw_mode": None, "per_alpha": None, "batch_size": 64}
    recorded = {**plugin, "resolved_settings": {"aw_mode": objectives.DEFAULT_AW_MODE}}
    assert method_fields(recorded) == method_fields(plugin)
