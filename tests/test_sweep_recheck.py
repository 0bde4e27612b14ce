"""A sweep's worker looks at its run directory again under the run's lock, and a worker
interrupted before its run starts is reported, not lost."""

from __future__ import annotations

import json
import signal
from multiprocessing import Pipe

import sweep_stubs
from conftest import TINY_RUN
from test_sweep import _interrupt_at

from ace_torchrl.experiments.sweep import _execute, plan
from ace_torchrl.experiments.sweep_local import _worker

TINY = {**TINY_RUN, "checkpoint_every": 20}


def test_a_run_another_sweep_finished_since_planning_is_not_deleted(tmp_path):
    """Planned as "train" (a directory without a checkpoint), then finished by another sweep
    over the same tree: the worker used to delete it and train it again."""
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    job.run_dir.mkdir(parents=True)
    (job.run_dir / "config.json").write_text("{}")
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    assert job.action == "train"
    (job.run_dir / "summary.json").write_text(json.dumps({"episodes": 60}))  # the other sweep
    result = _execute(job.action, job.config.to_dict(), 1)
    assert result["ok"] and result["skipped"] and result["summary"] == {"episodes": 60}
    assert (job.run_dir / "config.json").read_text() == "{}"  # untouched


def test_a_run_another_sweep_checkpointed_since_planning_is_resumed(tmp_path):
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    job.run_dir.mkdir(parents=True)  # planned as "train": no checkpoint yet
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    assert job.action == "train"
    _interrupt_at(job, 20)  # the other sweep's run, stopped with a checkpoint at episode 20
    (job.run_dir / "MARKER").write_text("")
    result = _execute(job.action, job.config.to_dict(), 1)
    assert result["ok"], result.get("traceback")
    assert result["summary"]["episodes"] == 60 and not result.get("skipped")
    assert (job.run_dir / "MARKER").exists()  # resumed in place, not deleted and retrained


def test_a_resume_another_sweep_finished_since_planning_is_skipped(tmp_path):
    """Planned as "resume", then finished by another sweep that kept no checkpoint: the
    resume was refused ("a finished run that kept no checkpoint") and the sweep failed."""
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    _interrupt_at(job, 20)
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    assert job.action == "resume"
    other = _execute(job.action, {**job.config.to_dict(), "keep_checkpoints": False}, 1)
    assert other["ok"] and not (job.run_dir / "checkpoints").exists()
    result = _execute(job.action, job.config.to_dict(), 1)
    assert result["ok"] and result["skipped"], result.get("error")
    assert result["summary"]["episodes"] == 60


def test_a_worker_interrupted_before_its_run_is_reported_not_raised():
    recv, send = Pipe(duplex=False)
    before = signal.getsignal(signal.SIGTERM)
    try:
        _worker(send, sweep_stubs.interrupted_before_the_run, "train", {}, 1)
    finally:
        signal.signal(signal.SIGTERM, before)  # _worker sets its process's own
    result = recv.recv()
    assert not result["ok"] and "interrupted before it started" in result["error"]
