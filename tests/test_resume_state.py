"""What a checkpoint keeps besides the models and the buffer: the CUDA generators of a CUDA
run, opened on the CPU first; a damaged run directory is refused by name."""

from __future__ import annotations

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
