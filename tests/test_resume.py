"""Runs that survive: kill -9 at any moment and resume to the same result; faults; signals."""

from __future__ import annotations

import csv
import json
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from conftest import tiny_config

from ace_torchrl.experiments import ConfigError, Run, TrainConfig
from ace_torchrl.experiments.checkpoint import CheckpointError, latest_checkpoint
from ace_torchrl.experiments.report.runs import _read_run
from ace_torchrl.experiments.runner import Interrupted, TrainingError

TIMING = {"wall_s", "env_steps_per_s"}  # the only columns that may differ between two runs


def config(run_dir: Path, **overrides) -> TrainConfig:
    return tiny_config(run_dir, **{"eval_every": 10, "checkpoint_every": 20, **overrides})


def rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def comparable(summary: dict) -> dict:
    out = {k: v for k, v in summary.items() if k not in ("wall_s", "peak_rss_mb")}
    out["phases"] = [{k: v for k, v in p.items() if k != "wall_s"} for p in summary["phases"]]
    return out


CHILD = """
import sys, time
from pathlib import Path
import ace_torchrl.experiments.checkpoint as ck
from ace_torchrl.experiments import Run, TrainConfig
cfg = TrainConfig.from_dict({config!r})
stall_at = {stall_at!r}
if stall_at is not None:  # stall inside the write of checkpoint `stall_at`, to be killed there
    original = ck._fsync_tree
    def stalling(root):
        if root.name.startswith(f".tmp-ckpt-{{stall_at:09d}}"):
            (Path(cfg.run_dir) / "STALLED").write_text("")
            time.sleep(120)
        original(root)
    ck._fsync_tree = stalling
Run(cfg).run()
"""


def kill_child(cfg: TrainConfig, *, wait_for: str, stall_at: int | None = None) -> None:
    code = CHILD.format(config=cfg.to_dict(), stall_at=stall_at)
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.time() + 240
    target = Path(cfg.run_dir) / wait_for
    while not target.exists():
        if child.poll() is not None:
            raise AssertionError(
                f"the child ended before {wait_for}: {child.stderr.read().decode()[-2000:]}"
            )
        assert time.time() < deadline, f"{wait_for} never appeared"
        time.sleep(0.02)
    child.send_signal(signal.SIGKILL)
    child.wait()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("whole") / "run"
    result = Run(config(run_dir)).run()
    return comparable(result.summary), rows(run_dir)


@pytest.mark.parametrize(
    "wait_for, stall_at",
    [
        ("checkpoints/ckpt-000000020/COMPLETE", None),  # killed between checkpoints
        ("STALLED", 40),  # killed while checkpoint 40 is being written
    ],
    ids=["between-checkpoints", "during-a-checkpoint-write"],
)
def test_sigkill_then_resume_equals_the_uninterrupted_run(
    tmp_path, uninterrupted, wait_for, stall_at
):
    run_dir = tmp_path / "run"
    kill_child(config(run_dir), wait_for=wait_for, stall_at=stall_at)
    assert not (run_dir / "summary.json").exists()
    if stall_at is not None:
        assert list((run_dir / "checkpoints").glob(".tmp-*"))  # the half-written one
    assert latest_checkpoint(run_dir).name == "ckpt-000000020"
    result = Run.resume(run_dir).run()
    summary, table = uninterrupted
    assert comparable(result.summary) == summary
    assert rows(run_dir) == table  # no duplicated, no missing rows
    assert [int(r["episodes"]) for r in rows(run_dir)] == list(range(10, 61, 10))
    assert not list((run_dir / "checkpoints").glob(".tmp-*"))


def _interrupt_at(run: Run, episode: int) -> Run:
    original = run._record_episodes

    def signal_once(batch):
        out = original(batch)
        if run.episodes == episode:
            run._stop = signal.SIGTERM  # what the handler does
        return out

    run._record_episodes = signal_once
    return run


# 10: before the first regular checkpoint; 20: the change and a regular checkpoint; 30: between
@pytest.mark.parametrize("episode", [10, 20, 30])
def test_sigterm_then_resume_equals_the_uninterrupted_run(tmp_path, uninterrupted, episode):
    run_dir = tmp_path / "run"
    with pytest.raises(Interrupted):
        _interrupt_at(Run(config(run_dir)), episode).run()
    assert latest_checkpoint(run_dir).name == f"ckpt-{episode:09d}"
    result = Run.resume(run_dir).run()
    summary, table = uninterrupted
    assert rows(run_dir) == table  # the same episodes after the interrupt, not merely as many
    assert comparable(result.summary) == summary


def test_sigterm_at_a_change_between_checkpoints_then_resume_equals_the_uninterrupted_run(
    tmp_path,
):
    # no scheduled checkpoint: at episode 20 the hook's reset (the change) is the last one
    whole = Run(config(tmp_path / "whole", checkpoint_every=0)).run()
    run_dir = tmp_path / "run"
    with pytest.raises(Interrupted):
        _interrupt_at(Run(config(run_dir, checkpoint_every=0)), 20).run()
    result = Run.resume(run_dir).run()
    assert rows(run_dir) == rows(tmp_path / "whole")
    assert comparable(result.summary) == comparable(whole.summary)


def test_sigterm_then_resume_equals_the_uninterrupted_run_on_mpe2(tmp_path):
    whole = Run(config(tmp_path / "whole", backend="mpe")).run()
    run_dir = tmp_path / "run"
    with pytest.raises(Interrupted):
        _interrupt_at(Run(config(run_dir, backend="mpe")), 30).run()
    result = Run.resume(run_dir).run()
    assert rows(run_dir) == rows(tmp_path / "whole")
    assert comparable(result.summary) == comparable(whole.summary)


def test_the_hook_never_fires_twice_or_skips_across_a_resume(tmp_path):
    run_dir = tmp_path / "run"
    cfg = config(run_dir, preset="continuous_1", episodes=120, checkpoint_every=30)
    kill_child(cfg, wait_for="checkpoints/ckpt-000000030/COMPLETE")
    summary = Run.resume(run_dir).run().summary
    assert summary["changes"] == [{"phase": 1, "episode": 20}, {"phase": 2, "episode": 70}]


def test_finished_runs_can_drop_their_checkpoints(tmp_path):
    run_dir = tmp_path / "run"
    Run(config(run_dir, keep_checkpoints=False)).run()
    assert (run_dir / "summary.json").exists() and not (run_dir / "checkpoints").exists()
    with pytest.raises(ConfigError, match=r"is a finished run .* nothing to resume"):
        Run.resume(run_dir)
    with pytest.raises(ConfigError, match=r"already holds a run .*: resume it with"):
        Run(config(run_dir))


def test_resuming_a_finished_run_changes_nothing(tmp_path):
    run_dir = tmp_path / "run"
    first = Run(config(run_dir)).run().summary
    again = Run.resume(run_dir).run().summary
    assert again == first
    assert len(rows(run_dir)) == 6


def test_resuming_a_finished_run_without_its_summary_trains_no_further(tmp_path):
    """Its end checkpoint sits at the schedule's end: the resume played one more batch
    before (70 of 60 episodes) and wrote a checkpoint past the end."""
    run_dir = tmp_path / "run"
    first = Run(config(run_dir)).run().summary
    before = rows(run_dir)
    (run_dir / "summary.json").unlink()
    again = Run.resume(run_dir).run().summary
    assert again["episodes"] == first["episodes"] == 60 and rows(run_dir) == before
    # the final cross-play evaluated again from the states it started from: the same draws
    # (the end checkpoint held the states from after it before, and new opponents were drawn)
    assert comparable(again) == comparable(first)
    assert latest_checkpoint(run_dir).name == "ckpt-000000060"


def test_a_run_that_fails_to_build_releases_its_directory(tmp_path, monkeypatch):
    """The directory's lock is taken while the run is built: a failure after it (a logger
    that cannot start, say) left it locked for the life of the process before."""
    import ace_torchrl.experiments.runner as runner_module

    def failing_logger(*args, **kwargs):
        raise RuntimeError("the logger cannot start")

    monkeypatch.setattr(runner_module, "make_logger", failing_logger)
    with pytest.raises(RuntimeError, match="cannot start"):
        Run(config(tmp_path / "run"))
    monkeypatch.undo()
    assert Run(config(tmp_path / "run")).run().summary["episodes"] == 60  # not "in use"


def test_resume_refuses_a_changed_config_or_schema(tmp_path):
    run_dir = tmp_path / "run"
    Run(config(run_dir)).run()
    saved = json.loads((run_dir / "config.json").read_text())
    edited = dict(saved, lr_actor=0.5)
    (run_dir / "config.json").write_text(json.dumps(edited))
    with pytest.raises(
        ConfigError, match=r"no longer matches the run's checkpoint \(lr_actor: 0.01 -> 0.5\)"
    ):
        Run.resume(run_dir)
    schema = dict(saved["schema"])
    schema["old_field"] = "int"
    del schema["tau"]
    (run_dir / "config.json").write_text(json.dumps(dict(saved, schema=schema)))
    with pytest.raises(
        ConfigError, match=r"'tau' is new in this version.*'old_field' no longer exists"
    ):
        Run.resume(run_dir)
    with pytest.raises(ConfigError, match="not a run directory"):
        Run.resume(tmp_path / "nothing")


def test_resume_refuses_a_damaged_record_by_name_and_skips_foreign_checkpoint_folders(tmp_path):
    """Valid JSON of the wrong shape, an unreadable checkpoint: a ConfigError naming the file,
    not a TypeError or torch's traceback; a ``ckpt-backup`` copy is not one of the run's."""
    run_dir = tmp_path / "run"
    Run(config(run_dir)).run()
    saved = (run_dir / "config.json").read_text()
    foreign = run_dir / "checkpoints" / "ckpt-backup"
    foreign.mkdir()
    (foreign / "COMPLETE").touch()
    resumed = Run.resume(run_dir)  # a finished run: run() gives its summary (and unlocks)
    assert resumed.episodes == json.loads(saved)["episodes"]
    assert resumed.run().summary == json.loads((run_dir / "summary.json").read_text())
    for content, message in [
        ("[]", r"is not a whole config \(it holds a list"),
        ('"x"', r"is not a whole config \(it holds a str"),
        ("{}", r"is not a whole config \(it holds no schema"),
        (json.dumps(dict(json.loads(saved), num_cells=5)), r"num_cells=5 is not allowed"),
    ]:
        (run_dir / "config.json").write_text(content)
        with pytest.raises(ConfigError, match=message):
            Run.resume(run_dir)
    (run_dir / "config.json").write_text(saved)
    newest = sorted((run_dir / "checkpoints").glob("ckpt-0*"))[-1]
    (newest / "state.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match=rf"checkpoint '.*{newest.name}' is unreadable"):
        Run.resume(run_dir)


def test_resume_finds_a_run_by_another_spelling_or_after_a_move(tmp_path, monkeypatch):
    """The run is where it is now: a relative path, or a copied tree, resumes it."""
    run_dir = tmp_path / "runs" / "run"
    cfg = config(run_dir, episodes=120, checkpoint_every=30)
    kill_child(cfg, wait_for="checkpoints/ckpt-000000030/COMPLETE")
    monkeypatch.chdir(tmp_path)
    run = Run.resume("runs/run")
    assert run.episodes >= 30 and run.config.run_dir == "runs/run"
    moved = tmp_path / "elsewhere"
    shutil.copytree(tmp_path / "runs", moved)
    summary = Run.resume(moved / "run").run().summary
    assert summary["episodes"] == 120 and (moved / "run" / "summary.json").exists()
    assert not (run_dir / "summary.json").exists()  # the original is left as it was


def test_resume_without_a_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    kill_child(config(run_dir), wait_for="metrics.csv")
    with pytest.raises(ConfigError, match=r"no complete checkpoint .* delete the directory"):
        Run.resume(run_dir)


def test_nan_in_a_reward_stops_with_its_name_and_episode(tmp_path):
    run = Run(config(tmp_path / "run"))
    original = run.env._step
    calls = {"n": 0}

    def poisoned(td):
        out = original(td)
        calls["n"] += 1
        if calls["n"] == 25 * 3 + 5:  # inside the 4th batch, after the checkpoint at 20
            out["agent", "reward"][0, 0] = float("nan")
        return out

    run.env._step = poisoned
    with pytest.raises(
        TrainingError,
        match=r"the reward of group 'agent' became nan at episode 30.*last good checkpoint is .*ckpt-000000020",
    ):
        run.run()
    # recorded as diverged, which a report tells from a run still going
    diverged = json.loads((tmp_path / "run" / "diverged.json").read_text())
    assert diverged["what"] == "the reward of group 'agent' became nan"
    assert diverged["episode"] == 30 and diverged["updates"] == run.updates
    record = _read_run(tmp_path / "run", "ma-d")
    assert record.problem.startswith(
        "diverged: the reward of group 'agent' became nan at episode 30"
    )
    assert Run.resume(tmp_path / "run").episodes == 20  # still loadable
    assert not (tmp_path / "run" / "diverged.json").exists()  # going on again


def test_a_nan_names_the_updates_made_before_it(tmp_path):
    """The count was the batches' before the one that failed: a NaN in a batch's second
    update said 'update 0', after one update had moved the parameters."""
    from ace_torchrl.experiments.maddpg import NonFiniteError

    run = Run(config(tmp_path / "run"))
    update, calls = run.agent.update, []

    def second_fails(sample):
        calls.append(run.episodes)
        if len(calls) == 2:
            raise NonFiniteError("loss_value", float("nan"))
        return update(sample)

    run.agent.update = second_fails
    with pytest.raises(
        TrainingError, match=r"loss_value became nan at episode \d+, after 1 updates;"
    ):
        run.run()
    assert calls[0] == calls[1]  # (both in one batch: the old count said 0)
    assert run.updates == 1
    assert json.loads((tmp_path / "run" / "diverged.json").read_text())["updates"] == 1


def test_nan_in_a_loss_or_gradient_stops_before_touching_the_parameters(tmp_path):
    run = Run(config(tmp_path / "run"))
    with torch.no_grad():
        run.agent.critic.rest.weights[0][0, 0, 0] = float("inf")
    before = [p.detach().clone() for p in run.agent.loss.parameters()]
    with pytest.raises(
        TrainingError,
        match=r"(loss_value|loss_actor|gradient of the \w+) became (nan|inf) at episode \d+",
    ):
        run.run()
    after = list(run.agent.loss.parameters())
    assert len(after) == len(before)
    for old, new in zip(before, after, strict=True):  # raised before any parameter moved
        assert torch.equal(old, new)
    assert not run.agent.optimizer.state  # Adam never stepped


def test_sigterm_writes_a_checkpoint_and_says_how_to_resume(tmp_path):
    run = _interrupt_at(Run(config(tmp_path / "run", checkpoint_every=0)), 30)
    with pytest.raises(
        Interrupted,
        match=r"SIGTERM at episode 30: checkpoint written to .*ckpt-000000030; resume with: ace-torchrl resume",
    ):
        run.run()
    resumed = Run.resume(tmp_path / "run")
    assert resumed.episodes == 30
    assert resumed.run().summary["episodes"] == 60


def test_a_real_sigterm_is_caught(tmp_path):
    run_dir = tmp_path / "run"
    code = textwrap.dedent(
        f"""
        from ace_torchrl.experiments.cli import main
        raise SystemExit(main(["train", "--run-dir", {str(run_dir)!r}, "--no-progress", "--episodes", "6000",
                               "--num-envs", "10", "--checkpoint-every", "0", "batch_size=64", "buffer_size=5000",
                               "learning_starts=300", "num_cells=16,16", "eval_episodes=8"]))
        """
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.time() + 120
    while (
        not (run_dir / "metrics.csv").exists()
        or len((run_dir / "metrics.csv").read_text().splitlines()) < 3
    ):
        assert time.time() < deadline and child.poll() is None
        time.sleep(0.05)
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=60)
    assert child.returncode == 143, err[-2000:]
    assert "resume with: ace-torchrl resume" in err and "Traceback" not in err
    assert latest_checkpoint(run_dir) is not None


def test_a_failing_checkpoint_write_keeps_the_previous_one(tmp_path, monkeypatch):
    import ace_torchrl.experiments.checkpoint as ck

    run = Run(config(tmp_path / "run"))
    original = ck._fsync_tree

    def full_disk(root):
        if "000000040" in root.name:
            raise OSError(28, "No space left on device")
        original(root)

    monkeypatch.setattr(ck, "_fsync_tree", full_disk)
    with pytest.raises(
        TrainingError,
        match=r"could not write checkpoint .*ckpt-000000040 \(the disk is full\); the previous checkpoint is intact",
    ):
        run.run()
    assert latest_checkpoint(tmp_path / "run").name == "ckpt-000000020"
    assert not list((tmp_path / "run" / "checkpoints").glob(".tmp-*"))
    with pytest.raises(CheckpointError):
        ck.write_checkpoint(
            tmp_path / "run", 99, lambda p: (_ for _ in ()).throw(OSError(13, "Permission denied"))
        )


def test_a_full_disk_under_the_records_is_a_training_error(tmp_path, monkeypatch):
    """metrics.csv and summary.json writes raised a raw OSError before (and left an empty
    summary.json.tmp, or an empty metrics.csv that made the directory read as a run)."""
    import ace_torchrl.experiments.checkpoint as checkpoint_module
    import ace_torchrl.experiments.recording as recording

    real_write = recording.MetricsCSV.write

    def full_at_40(self, row):
        if row["episodes"] >= 40:
            raise OSError(28, "No space left on device")
        real_write(self, row)

    monkeypatch.setattr(recording.MetricsCSV, "write", full_at_40)
    with pytest.raises(
        TrainingError, match=r"records \(the disk is full\) at episode 40; the last good .*000020"
    ):
        Run(config(tmp_path / "a")).run()
    monkeypatch.undo()
    assert Run.resume(tmp_path / "a").run().summary["episodes"] == 60  # and it resumes

    real_replace = checkpoint_module.os.replace

    def full_at_summary(src, dst):
        if str(dst).endswith("summary.json"):
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(checkpoint_module.os, "replace", full_at_summary)
    with pytest.raises(TrainingError, match="the disk is full"):
        Run(config(tmp_path / "b")).run()
    assert not list((tmp_path / "b").glob("summary.json*"))
    monkeypatch.undo()

    def no_header(self):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recording.csv.DictWriter, "writeheader", no_header)
    with pytest.raises(TrainingError, match=r"could not open metrics.csv \(the disk is full\)"):
        Run(config(tmp_path / "c")).run()
    monkeypatch.undo()
    assert not (tmp_path / "c" / "metrics.csv").exists()
    assert Run(config(tmp_path / "c")).run().summary["episodes"] == 60  # not "holds a run"


def test_a_torch_save_failure_is_a_checkpoint_error(tmp_path):
    """torch.save on a full disk raises RuntimeError, not OSError: a raw traceback and a
    leftover .tmp-ckpt-* before."""
    import ace_torchrl.experiments.checkpoint as ck

    def fill(tmp):
        (tmp / "state.pt").write_bytes(b"")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    with pytest.raises(
        CheckpointError,
        match=r"ckpt-000000007 \(\[enforce fail.*is the disk full\?\); the previous",
    ):
        ck.write_checkpoint(tmp_path / "run", 7, fill)
    assert list((tmp_path / "run" / "checkpoints").iterdir()) == []


def test_unwritable_run_dir_is_refused_before_anything(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("")

    def no_env(*args, **kwargs):
        raise AssertionError("the env was built before the run_dir was refused")

    monkeypatch.setattr(Run, "_make_env", no_env)
    for run_dir in (blocker, blocker / "run"):
        with pytest.raises(ConfigError, match=rf"cannot be a directory: '{blocker}' is a file"):
            Run(config(run_dir))


def test_metrics_rows_reach_the_disk_before_each_checkpoint_counts_them(tmp_path, monkeypatch):
    """metrics.csv was only flushed: a power loss could keep a checkpoint (fsync'ed) and lose
    the rows it counts, and the resumed run's record went on after a gap."""
    import os

    import ace_torchrl.experiments.recording as recording

    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    monkeypatch.setattr(recording.os, "fsync", fsync)
    run_dir = tmp_path / "run"
    Run(config(run_dir)).run()  # 60 episodes, checkpoints at 20, 40 and the end
    # one per checkpoint (the last one kept), and one before summary.json is written
    assert synced.count("metrics.csv") == 4
    assert [c.name for c in (run_dir / "checkpoints").iterdir()] == ["ckpt-000000060"]
    # a record shorter than its checkpoint's count is refused, not resumed after a gap
    (run_dir / "summary.json").unlink()
    lines = (run_dir / "metrics.csv").read_text().splitlines(keepends=True)
    (run_dir / "metrics.csv").write_text("".join(lines[:3]))
    with pytest.raises(
        ConfigError, match=r"holds 2 rows, fewer than the 6 its checkpoint ckpt-000000060 counts"
    ):
        Run.resume(run_dir)


def test_resume_of_a_read_only_run_dir_is_refused_with_its_name(tmp_path, monkeypatch):
    """RUN_DIR/.lock cannot be made in a read-only directory: a raw PermissionError before."""
    import errno
    import os

    import ace_torchrl.experiments.checkpoint as ck

    run_dir = tmp_path / "run"
    Run(config(run_dir)).run()
    (run_dir / "summary.json").unlink()  # resumable (a finished run keeps its checkpoints)
    real_open = os.open

    def read_only(path, *args, **kwargs):
        if str(path).endswith(".lock"):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(ck.os, "open", read_only)
    with pytest.raises(ConfigError, match=r"run_dir='.*run' is not writable: Permission denied"):
        Run.resume(run_dir)


class _FakeLogger:
    """Stands in for the wandb logger: records what the run gives it."""

    def __init__(self, seen: list, **kwargs) -> None:
        self.seen, self.finished = seen, []
        seen.append(self)
        self.kwargs = kwargs

    def log_metrics(self, metrics, step=None) -> None:
        pass

    def log_scalar(self, name, value, step=None) -> None:
        pass

    def finish(self, exit_code: int = 0) -> None:
        self.finished.append(exit_code)


def test_a_resumed_wandb_run_continues_the_same_wandb_run(tmp_path, monkeypatch):
    """One wandb run id per run directory, made at its start and passed on every resume
    (TorchRL's WandbLogger resumes with ``resume="allow"``); each logger is finished, a
    finished run's too."""
    import ace_torchrl.experiments.runner as runner_module

    seen: list[_FakeLogger] = []
    monkeypatch.setattr(
        runner_module,
        "make_logger",
        lambda kind, run_dir, name, **kw: _FakeLogger(seen, kind=kind, **kw),
    )
    run_dir = tmp_path / "run"
    Run(config(run_dir, logger="wandb")).run()
    Run.resume(run_dir).run()  # a finished run: nothing to train, its logger finished
    ids = [logger.kwargs["run_id"] for logger in seen]
    assert len(ids) == 2 and ids[0] == ids[1] and len(ids[0]) >= 8
    assert (run_dir / "wandb_run_id").read_text().strip() == ids[0]
    assert [logger.finished for logger in seen] == [[0], [0]]  # once each, done
    Run(config(tmp_path / "other", logger="wandb"))
    assert seen[-1].kwargs["run_id"] != ids[0]  # another run, another id
    Run(config(tmp_path / "csv"))
    assert seen[-1].kwargs["run_id"] is None  # no wandb: no id


class _Crash(BaseException):
    """A crash in the middle of a run (not an ``Exception``: the logger's guard lets it by)."""


class _StepRecorder:
    def __init__(self, steps: list, crash_at: int | None = None) -> None:
        self.steps, self.crash_at = steps, crash_at

    def log_metrics(self, metrics, step=None) -> None:
        self.steps.append(("train", step))
        if step == self.crash_at:
            raise _Crash

    def log_scalar(self, name, value, step=None) -> None:
        self.steps.append((name, step))


def _crashed_at_40(tmp_path, monkeypatch, *later: list) -> tuple[Path, list]:
    """A wandb run that crashed at episode 40 (its checkpoint at 20): the steps its logger got,
    and each later ``Run``'s logger writing into the next list of ``later``."""
    import ace_torchrl.experiments.runner as runner_module
    from ace_torchrl.experiments.recording import SafeLogger

    first: list = []
    loggers = iter(
        [SafeLogger(_StepRecorder(first, crash_at=40))]
        + [SafeLogger(_StepRecorder(steps)) for steps in later]
    )
    monkeypatch.setattr(runner_module, "make_logger", lambda *a, **kw: next(loggers))
    run_dir = tmp_path / "run"
    with pytest.raises(_Crash):
        Run(config(run_dir, logger="wandb")).run()
    return run_dir, first


def test_a_resume_sends_the_logger_no_step_twice(tmp_path, monkeypatch):
    """A crash at episode 40 resumes from the checkpoint at 20 and plays 30 and 40 again
    (metrics.csv drops its rows after the checkpoint); wandb or TensorBoard already has them,
    so they are not sent again, and the logger gets every step once."""
    second: list = []
    run_dir, first = _crashed_at_40(tmp_path, monkeypatch, second)
    assert latest_checkpoint(run_dir).name == "ckpt-000000020"
    assert [int(r["episodes"]) for r in rows(run_dir)] == [10, 20, 30, 40]
    Run.resume(run_dir).run()
    assert [int(r["episodes"]) for r in rows(run_dir)] == list(range(10, 61, 10))
    train = [step for name, step in first + second if name == "train"]
    assert train == list(range(10, 61, 10))  # 30 and 40 once, before the crash
    assert [step for name, step in second if name == "train"] == [50, 60]
    assert [s for name, s in first + second if name == "env/phase"] == [20]  # the change, once


def test_a_second_crash_before_the_next_checkpoint_sends_no_step_twice(tmp_path, monkeypatch):
    """Pre-empted twice: the first attempt sent 30 and 40, the second (from 20) was killed
    after its row 30; the third (from 20 again, 30 the only row dropped) still skips 40,
    the first attempt's: the mark is kept in the run directory, not read off metrics.csv."""
    from ace_torchrl.experiments.recording import MetricsCSV

    later: list = []
    run_dir, first = _crashed_at_40(tmp_path, monkeypatch, later, later)
    write = MetricsCSV.write

    def killed_after_30(self, row):
        write(self, row)
        if row["episodes"] == 30:
            raise _Crash

    monkeypatch.setattr(MetricsCSV, "write", killed_after_30)
    with pytest.raises(_Crash):
        Run.resume(run_dir).run()
    assert [int(r["episodes"]) for r in rows(run_dir)] == [10, 20, 30]
    monkeypatch.setattr(MetricsCSV, "write", write)
    Run.resume(run_dir).run()
    assert [int(r["episodes"]) for r in rows(run_dir)] == list(range(10, 61, 10))
    assert [step for name, step in first + later if name == "train"] == list(range(10, 61, 10))
    assert json.loads((run_dir / "logged_through.json").read_text())["through"] == 40


def test_a_resume_that_logs_elsewhere_sends_the_replayed_steps(tmp_path, monkeypatch):
    """A run that logged to one wandb project and resumes into another (a sweep rerun with
    another --wandb-project): the new one has none of the first attempt's steps, so none is
    skipped."""
    second: list = []
    run_dir, _ = _crashed_at_40(tmp_path, monkeypatch, second)
    Run.resume(run_dir, bookkeeping={"wandb_project": "elsewhere"}).run()
    assert [step for name, step in second if name == "train"] == [30, 40, 50, 60]


def test_a_change_is_logged_after_its_metrics_row(tmp_path, monkeypatch):
    """``env/phase`` goes to the logger after its row is in metrics.csv: a kill between the
    two leaves the change out of the logger, and the resume (which replays the row) sends it;
    the other order would send it twice."""
    import ace_torchrl.experiments.runner as runner_module
    from ace_torchrl.experiments.recording import MetricsCSV, SafeLogger

    order: list = []
    write = MetricsCSV.write

    def noted(self, row):
        write(self, row)
        order.append(("row", row["episodes"]))

    monkeypatch.setattr(MetricsCSV, "write", noted)
    monkeypatch.setattr(
        runner_module, "make_logger", lambda *a, **kw: SafeLogger(_StepRecorder(order))
    )
    Run(config(tmp_path / "run", logger="wandb")).run()
    change = order.index(("env/phase", 20))
    assert order[change - 2 : change] == [("row", 20), ("train", 20)]


def test_a_run_directory_is_run_by_one_process_at_a_time(tmp_path):
    # before, a resume beside a live run trained it a second time, racing on its files
    run_dir = tmp_path / "run"
    live = Run(config(run_dir))
    with pytest.raises(ConfigError, match=r"is in use by another process \(pid \d+\)"):
        Run.resume(run_dir)
    holder = subprocess.Popen(  # a lock held by another process (a sweep beside this one)
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; "
            "from ace_torchrl.experiments.checkpoint import lock_run_dir; "
            f"lock_run_dir(Path({str(tmp_path)!r})); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
    )
    try:
        assert holder.stdout.readline().strip() == b"held"
        with pytest.raises(ConfigError, match=rf"pid {holder.pid}\)"):
            Run(config(tmp_path))
    finally:
        holder.kill()
        holder.wait()
    summary = live.run().summary
    resumed = Run.resume(run_dir)  # the run's end gave the lock up
    assert comparable(resumed.run().summary) == comparable(summary)
