"""What a checkpoint keeps besides the models and the buffer: the CUDA generators of a CUDA
run, opened on the CPU first; a damaged run directory is refused by name."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from test_resume import _interrupt_at, config

import ace_torchrl.experiments.persistence as persistence
from ace_torchrl.experiments import ConfigError, Run
from ace_torchrl.experiments.checkpoint import latest_checkpoint
from ace_torchrl.experiments.runner import Interrupted


def _stopped_at_20(run_dir: Path) -> Path:
    with pytest.raises(Interrupted):
        _interrupt_at(Run(config(run_dir)), 20).run()
    return latest_checkpoint(run_dir)


def test_a_cpu_runs_checkpoint_holds_no_cuda_state(tmp_path):
    ckpt = _stopped_at_20(tmp_path / "run")
    assert torch.load(ckpt / "state.pt", weights_only=False)["rng"]["cuda"] is None


def test_a_cuda_runs_generators_are_checkpointed_and_restored(tmp_path, monkeypatch):
    """A CUDA run draws its exploration noise from the device's generator: a resume that
    reseeded it (and no more) replayed other noise than the uninterrupted run. There is no GPU
    here, so the CUDA calls themselves are stood in for; what is kept and handed back is real."""
    marker = [torch.arange(8, dtype=torch.uint8), torch.arange(8, 16, dtype=torch.uint8)]
    monkeypatch.setattr(persistence, "_cuda_rng_state", lambda: marker)
    ckpt = _stopped_at_20(tmp_path / "run")
    saved = torch.load(ckpt / "state.pt", weights_only=False)["rng"]["cuda"]
    assert [s.tolist() for s in saved] == [s.tolist() for s in marker]
    restored = []
    monkeypatch.setattr(persistence, "_restore_cuda_rng", restored.append)
    Run.resume(tmp_path / "run")
    assert len(restored) == 1 and [s.tolist() for s in restored[0]] == [m.tolist() for m in marker]


def test_restoring_the_cuda_generators_needs_cuda_and_skips_what_is_not_there(monkeypatch):
    calls = []
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, d: calls.append((s.tolist(), d)))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    persistence._restore_cuda_rng([torch.zeros(2, dtype=torch.uint8)])
    assert calls == []  # a host without CUDA (the run is refused there, naming the device)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    persistence._restore_cuda_rng(None)  # a CPU run's checkpoint
    persistence._restore_cuda_rng(
        [torch.zeros(2, dtype=torch.uint8), torch.ones(2, dtype=torch.uint8)]
    )
    assert calls == [([0, 0], 0)]  # saved on two GPUs, resumed on one


def test_a_checkpoint_is_opened_on_the_cpu(tmp_path, monkeypatch):
    """A CUDA run's state.pt opened as saved needs CUDA: on a host without it, the resume
    died in torch.load with a raw traceback before it could name the device."""
    _stopped_at_20(tmp_path / "run")
    seen = []
    original = torch.load

    def load(*args, **kwargs):
        if str(args[0]).endswith("state.pt"):  # not the buffer's own loads
            seen.append(kwargs.get("map_location"))
        return original(*args, **kwargs)

    monkeypatch.setattr(torch, "load", load)
    Run.resume(tmp_path / "run")
    assert seen == ["cpu"]


def test_a_damaged_config_json_is_refused_by_name(tmp_path):
    run_dir = tmp_path / "run"
    _stopped_at_20(run_dir)
    (run_dir / "config.json").write_text('{"seed": 0,')  # cut short
    with pytest.raises(ConfigError, match=r"config.json' is not a whole config"):
        Run.resume(run_dir)


def _write(run_dir: Path, episodes: int, text: str) -> Path:
    from ace_torchrl.experiments.checkpoint import write_checkpoint

    return write_checkpoint(run_dir, episodes, lambda tmp: (tmp / "state.txt").write_text(text))


def test_rewriting_a_checkpoint_of_the_same_episode_replaces_it(tmp_path):
    _write(tmp_path, 20, "first")
    final = _write(tmp_path, 20, "second")
    assert (final / "state.txt").read_text() == "second"
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [final.name]


def test_a_kill_inside_a_rewrite_keeps_the_checkpoint_it_replaced(tmp_path, monkeypatch):
    """The old checkpoint of the episode was deleted before the new one was renamed into
    place: a kill between the two left no checkpoint at all. It is now set aside, and put
    back by the next resume (or sweep worker) if the new one never arrived."""
    import os

    from ace_torchrl.experiments import checkpoint as ck

    _write(tmp_path, 20, "first")
    real_rename = os.rename

    def killed_at_the_second_rename(src, dst):
        if Path(src).name.startswith(".tmp-"):
            raise KeyboardInterrupt  # stands in for the kill: nothing after it runs
        real_rename(src, dst)

    monkeypatch.setattr(ck.os, "rename", killed_at_the_second_rename)
    with pytest.raises(KeyboardInterrupt):
        _write(tmp_path, 20, "second")
    monkeypatch.setattr(ck.os, "rename", real_rename)
    assert ck.latest_checkpoint(tmp_path) is None  # set aside, as the kill left it
    ck.clean_temporary(tmp_path)  # what a resume does first
    final = ck.latest_checkpoint(tmp_path)
    assert final is not None and (final / "state.txt").read_text() == "first"
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [final.name]


def test_a_kill_inside_a_checkpoints_deletion_leaves_no_half_of_it_complete(tmp_path, monkeypatch):
    """``rmtree`` deleted a checkpoint's files before its COMPLETE marker: a kill midway left
    a checkpoint that still counted as complete, and its resume crashed on the lost buffer.
    A finished run that kept no checkpoint then crashed where it should say there is none."""
    from ace_torchrl.experiments import checkpoint as ck

    run_dir = tmp_path / "run"
    real_rmtree = shutil.rmtree

    def killed_before_the_markers(path, ignore_errors=False):
        if not (run_dir / "summary.json").exists():  # the run's own, until its end
            return real_rmtree(path, ignore_errors=ignore_errors)
        for f in sorted(Path(path).rglob("*"), reverse=True):  # every file but the markers
            if f.is_file() and f.name != ck.MARKER:
                f.unlink()
        raise KeyboardInterrupt  # then the kill: nothing after it runs

    monkeypatch.setattr(ck.shutil, "rmtree", killed_before_the_markers)
    with pytest.raises(KeyboardInterrupt):
        Run(config(run_dir, keep_checkpoints=False)).run()
    monkeypatch.setattr(ck.shutil, "rmtree", real_rmtree)
    assert (run_dir / "summary.json").exists()
    assert ck.latest_checkpoint(run_dir) is None  # the half-deleted one is not complete
    with pytest.raises(ConfigError, match=r"is a finished run .* nothing to resume"):
        Run.resume(run_dir)  # (its clean_temporary removed what the kill left)
    assert not list((run_dir / "checkpoints").iterdir())


def test_a_damaged_buffer_in_a_checkpoint_is_refused_by_name(tmp_path):
    run_dir = tmp_path / "run"
    ckpt = _stopped_at_20(run_dir)
    metadata = next((ckpt / "buffer").rglob("*.json"))
    metadata.write_text("{")  # cut short
    with pytest.raises(ConfigError, match=r"ckpt-000000020' has an unreadable replay buffer"):
        Run.resume(run_dir)
    with pytest.raises(ConfigError, match="unreadable replay buffer"):  # the lock was
        Run.resume(run_dir)  # released: a second try is refused the same way
    before = (run_dir / "config.json").read_bytes()
    with pytest.raises(ConfigError, match="unreadable replay buffer"):  # a refused resume
        Run.resume(run_dir, bookkeeping={"wandb_project": "elsewhere"})  # leaves config.json
    assert (run_dir / "config.json").read_bytes() == before  # as it was


@pytest.mark.parametrize("left", ["summary.json", "checkpoints", "logged_through.json"])
def test_a_new_run_refuses_a_directory_an_earlier_run_left_records_in(tmp_path, left):
    """Only metrics.csv was checked: a stale checkpoint outranked the new run's (each new one
    was deleted as older), a stale summary.json marked the new run finished for a sweep, a
    stale logged_through.json made its logger skip steps."""
    run_dir = tmp_path / "run"
    Run(config(run_dir)).run()
    for name in ("metrics.csv", "summary.json", "checkpoints", "logged_through.json"):
        if name != left:
            path = run_dir / name
            shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
    with pytest.raises(ConfigError, match=rf"already holds a run \({left}\)"):
        Run(config(run_dir, seed=1))


def test_records_are_on_the_disk_before_the_checkpoints_that_could_rewrite_them_go(
    tmp_path, monkeypatch
):
    """write_atomic synced neither its file nor the directory, and a finished run deleted its
    checkpoints before its last rows and its summary.json were on the disk: a power loss
    could leave an empty summary.json, a short metrics.csv and nothing to rewrite them."""
    import os

    from ace_torchrl.experiments import checkpoint as ck

    events = []
    real_fsync, real_remove = os.fsync, ck.remove_checkpoints

    def fsync(fd):
        events.append(("fsync", Path(os.readlink(f"/proc/self/fd/{fd}")).name))
        real_fsync(fd)

    def remove(run_dir):
        events.append(("remove", "checkpoints"))
        real_remove(run_dir)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr("ace_torchrl.experiments.runner.remove_checkpoints", remove)
    run_dir = tmp_path / "run"
    Run(config(run_dir, keep_checkpoints=False)).run()
    end = events[events.index(("remove", "checkpoints")) - 3 :]
    assert end == [
        ("fsync", "metrics.csv"),  # the last rows
        ("fsync", "summary.json.tmp"),  # the summary, then its directory entry
        ("fsync", "run"),
        ("remove", "checkpoints"),
    ]


def test_a_resume_that_cannot_write_its_new_bookkeeping_is_refused_and_lets_go(
    tmp_path, monkeypatch
):
    """The rewrite of config.json comes after the run is built: a full disk there let an
    OSError out with the collector (and a wandb run) left open. It is a ConfigError, the
    lock is released, config.json is as it was, and a plain resume then goes on."""
    import errno

    run_dir = tmp_path / "run"
    _stopped_at_20(run_dir)
    before = (run_dir / "config.json").read_bytes()
    written = persistence.write_atomic

    def full(path, text):
        if Path(path).name == "config.json":
            raise OSError(errno.ENOSPC, "No space left on device")
        return written(path, text)

    monkeypatch.setattr(persistence, "write_atomic", full)
    with pytest.raises(ConfigError, match=r"config.json' with the new bookkeeping .*nothing was"):
        Run.resume(run_dir, bookkeeping={"wandb_project": "elsewhere"})
    monkeypatch.undo()
    assert (run_dir / "config.json").read_bytes() == before
    assert Run.resume(run_dir).run().summary["episodes"] > 20  # the lock was let go


@pytest.fixture
def threads():
    """torch's thread count now, set back after the test."""
    before = torch.get_num_threads()
    yield before
    torch.set_num_threads(before)


def test_a_resume_at_another_thread_count_warns_and_records_each_stretch(tmp_path, threads):
    """Another thread count computes other floats (a sweep picks its count by the free
    memory): a resume at another one warned nowhere, and summary.json named only the count
    the run ended at, so a report paired the seed as if it had run on one platform."""
    run_dir = tmp_path / "run"
    _stopped_at_20(run_dir)
    torch.set_num_threads(threads + 1)
    with pytest.warns(
        UserWarning,
        match=rf"another platform \(torch_threads: {threads} -> {threads + 1}\).*"
        rf"torch.set_num_threads\({threads}\) first",
    ):
        run = Run.resume(run_dir)
    summary = run.run().summary
    assert [(p["from_episode"], p["torch_threads"]) for p in summary["platforms"]] == [
        (0, threads),
        (20, threads + 1),
    ]
    assert summary["platform"]["torch_threads"] == threads + 1


def test_a_resume_matching_threads_runs_at_the_runs_count_as_if_uninterrupted(
    tmp_path, threads, recwarn
):
    """The CLI's resume and a sweep's rerun own their process: they set the run's count."""
    whole = Run(config(tmp_path / "whole")).run().summary
    run_dir = tmp_path / "run"
    _stopped_at_20(run_dir)
    torch.set_num_threads(threads + 1)
    run = Run.resume(run_dir, match_threads=True)
    assert torch.get_num_threads() == threads
    assert not [w for w in recwarn if "platform" in str(w.message)]
    summary = run.run().summary
    assert (
        summary["platforms"] == whole["platforms"] == [{"from_episode": 0, **summary["platform"]}]
    )
    assert summary["final_eval"] == whole["final_eval"]


def test_a_refused_resume_keeps_the_thread_count_and_a_finished_one_checks_nothing(
    tmp_path, threads, recwarn
):
    """A refused resume neither warned of the platform nor left the process at the run's
    count; a finished run's resume (it hands back its summary) warned that its floats would
    differ, and set the count, though it computes nothing."""
    run_dir = tmp_path / "run"
    _stopped_at_20(run_dir)
    torch.set_num_threads(threads + 1)
    with pytest.raises(ConfigError, match="logger"):
        Run.resume(run_dir, bookkeeping={"logger": "bogus"}, match_threads=True)
    with pytest.raises(ConfigError, match="logger"):
        Run.resume(run_dir, bookkeeping={"logger": "bogus"})
    assert torch.get_num_threads() == threads + 1
    assert not [w for w in recwarn if "platform" in str(w.message)]
    torch.set_num_threads(threads)
    summary = Run.resume(run_dir).run().summary  # finished at this count, its checkpoint kept
    torch.set_num_threads(threads + 1)
    again = Run.resume(run_dir, match_threads=True)
    assert torch.get_num_threads() == threads + 1
    assert again.run().summary == summary
    assert not [w for w in recwarn if "platform" in str(w.message)]
