"""Sweeps: seed and method parsing, skip/resume planning, the local and the Ray executors."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal

import pytest
import sweep_stubs
import torch
from conftest import TINY_RUN

from ace_torchrl.experiments import ConfigError, Run, sweep_local
from ace_torchrl.experiments import sweep as sweep_module
from ace_torchrl.experiments.cli import main
from ace_torchrl.experiments.sweep import (
    RUN_MEMORY_MB,
    parse_methods,
    parse_seeds,
    plan,
    resolve_workers,
    run_sweep,
)

# Every run of these sweeps: 60 ablation episodes (change at 20) with 10 worlds, ~2 s each.
TINY = {**TINY_RUN, "checkpoint_every": 20}


class TestParsing:
    @pytest.mark.parametrize(
        ("text", "seeds"),
        [("0-4", [0, 1, 2, 3, 4]), ("3", [3]), ("0,2,5", [0, 2, 5]), (" 0-1 , 7 ", [0, 1, 7])],
    )
    def test_seeds(self, text, seeds):
        assert parse_seeds(text) == seeds

    @pytest.mark.parametrize(
        ("text", "message"),
        [
            ("", "seeds must look like"),
            ("  ", "seeds must look like"),
            ("4-0", "the range '4-0' is empty"),
            ("0-x", "'0-x' is not a seed or a range"),
            ("1,,2", "'' is not a seed or a range"),
            ("-1", "'-1' is not a seed or a range"),
            ("0-2,2", "lists a seed twice"),
            # one run's evaluation env would be seeded as the other's training env
            ("3,10003", "seeds: 3 and 10003 both named: seed 3's evaluation env is seeded"),
            ("10002,0-4", "2 and 10002 both named"),
            # refused before the range is expanded (it filled the memory, or overflowed)
            ("0-4294967295", "'0-4294967295' goes past the largest seed"),
            ("0-99999999999999999999", "goes past the largest seed"),
            # a huge range under the largest seed: a MemoryError traceback, or 1e8 configs
            ("0-4294957295", r"'0-4294957295' names more than 10000 seeds"),
            ("0-9998,20000-20001", "names more than 10000 seeds"),
        ],
    )
    def test_bad_seeds(self, text, message):
        with pytest.raises(ConfigError, match=message):
            parse_seeds(text)

    def test_methods_with_overrides_get_their_own_label(self):
        assert parse_methods("ma-s, ace-d, ace-d:aw_mode=paper_signed") == [
            ("ma-s", "ma-s", {}),
            ("ace-d", "ace-d", {}),
            ("ace-d-paper_signed", "ace-d", {"aw_mode": "paper_signed"}),
        ]
        # a value with commas ("'32' is not a method" before), then another method
        assert parse_methods("ace-d:num_cells=32,32;aw_mode=robust,ma-d,es:num_cells=8,8") == [
            ("ace-d-32x32-robust", "ace-d", {"num_cells": (32, 32), "aw_mode": "robust"}),
            ("ma-d", "ma-d", {}),
            ("es-8x8", "es", {"num_cells": (8, 8)}),
        ]

    def test_different_runs_sharing_a_label_are_told_apart_by_their_keys(self):
        # both were 'ace-d-256' and refused as "the same run twice"
        assert parse_methods("ace-d:batch_size=256,ace-d:num_envs=256,ma-d") == [
            ("ace-d-batch_size_256", "ace-d", {"batch_size": 256}),
            ("ace-d-num_envs_256", "ace-d", {"num_envs": 256}),
            ("ma-d", "ma-d", {}),
        ]
        # a label another run's value spells out: refused, naming it
        text = "ace-d:aw_mode=robust,ace-d:aw_stop=robust,ace-d:wandb_group=aw_mode_robust"
        with pytest.raises(
            ConfigError, match=r"two runs the label\(s\) \['ace-d-aw_mode_robust'\]"
        ):
            parse_methods(text)

    def test_a_label_keeps_its_runs_inside_their_tree(self, tmp_path):
        """A value becomes part of a folder's name: no value may climb out of the preset's
        tree (``_execute`` empties a run folder that has no checkpoint) or nest a run."""
        (label, _, overrides), *_ = parse_methods("ma-d:wandb_group=../../../escaped")
        assert label == "ma-d-.._.._.._escaped" and overrides == {"wandb_group": "../../../escaped"}
        assert parse_methods("ma-d:wandb_group=a/b")[0][0] == "ma-d-a_b"
        text = 'ma-d:env_options={"observe_vel": false}'
        assert parse_methods(text)[0][0] == "ma-d-observe_vel_False"
        job = plan("ablation", "ma-d:wandb_group=../../x", "0", tmp_path, **TINY)[0]
        assert job.run_dir.resolve().parent.parent == (tmp_path / "ablation").resolve()
        with pytest.raises(ConfigError, match=r"is 1\d\d characters, over 120"):
            parse_methods("ma-d:wandb_group=" + "g" * 120)

    @pytest.mark.parametrize(
        ("text", "message"),
        [
            ("", "comma-separated list"),
            ("ma-d,maddpg", "'maddpg' is not a method"),
            ("ace-d:num_cells=32,32,maddpg", "'maddpg' is not a method"),
            ("ma-d,ma-d", "names the same run twice"),
            ("ace-d:aw_mode=robust;seed=1,ace-d:seed=1;aw_mode=robust", "same run twice"),
            ("ace-d:aw_mode", "key=value"),
            ("ma-d:lr_actor=1;lr_actor=2", "'lr_actor' is given twice"),
        ],
    )
    def test_bad_methods(self, text, message):
        with pytest.raises(ConfigError, match=message):
            parse_methods(text)


class TestPlan:
    def test_two_labels_of_one_computation_are_refused(self, tmp_path):
        """``ace-d:aw_mode=robust`` is ``ace-d`` (robust is the default): planned twice, the
        same run was trained twice under two labels, and reported as two methods."""
        for methods in (
            "ace-d,ace-d:aw_mode=robust",
            "ma-d,ma-d:wandb_group=other",
            "es,es:es_min_window=64",  # the batch size: the replay's None fields were not read
            "per,per:per_alpha=0.6;per_beta=0.4",
        ):
            with pytest.raises(ConfigError, match=r"are the same run \(the overrides give"):
                plan("ablation", methods, "0-1", tmp_path, **TINY)
        assert len(plan("ablation", "ace-d,ace-d:aw_mode=one_plus", "0", tmp_path, **TINY)) == 2

    def test_layout_group_and_validation_before_anything(self, tmp_path):
        jobs = plan("ablation", "ma-d,es", "0-1", tmp_path, **TINY)
        assert [(j.label, j.config.seed, j.action) for j in jobs] == [
            ("ma-d", 0, "train"),
            ("ma-d", 1, "train"),
            ("es", 0, "train"),
            ("es", 1, "train"),
        ]
        assert jobs[3].run_dir == tmp_path / "ablation" / "es" / "seed1"
        assert {j.config.wandb_group for j in jobs} == {"ablation"}
        assert not (tmp_path / "ablation").exists()  # planning writes nothing

    def test_bad_input_is_refused_before_any_run(self, tmp_path):
        with pytest.raises(ConfigError, match="preset"):
            plan("nope", "ma-d", "0", tmp_path)
        with pytest.raises(ConfigError, match="batch_size"):
            plan("ablation", "ma-d", "0", tmp_path, batch_size=0)
        # a per-method override that the method cannot use names the field
        with pytest.raises(ConfigError, match="aw_mode"):
            plan("ablation", "ma-d:aw_mode=paper_signed", "0", tmp_path)
        assert not (tmp_path / "ablation").exists()

    def test_a_methods_own_wandb_group_wins(self, tmp_path):
        """It raised a TypeError ("multiple values for keyword argument 'wandb_group'")."""
        jobs = plan("ablation", "ma-d:wandb_group=mine,es", "0", tmp_path, **TINY)
        assert [j.config.wandb_group for j in jobs] == ["mine", "ablation"]
        jobs = plan("ablation", "ma-d:wandb_group=mine,es", "0", tmp_path, wandb_group="g")
        assert [j.config.wandb_group for j in jobs] == ["mine", "g"]

    def test_a_device_this_machine_lacks_is_refused_before_a_local_sweep_starts(
        self, tmp_path, monkeypatch
    ):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
        jobs = plan("ablation", "ma-d", "0", tmp_path, device="cuda", **TINY)  # Ray's may have it
        with pytest.raises(ConfigError, match="device='cuda' was asked for"):
            run_sweep(jobs, workers=1)
        assert not (tmp_path / "ablation").exists()

    def test_finished_skipped_interrupted_resumed_dead_restarted(self, tmp_path):
        root = tmp_path / "ablation"
        (root / "ma-d" / "seed0").mkdir(parents=True)
        (root / "ma-d" / "seed0" / "summary.json").write_text("{}")
        (root / "ma-d" / "seed1" / "checkpoints" / "ckpt-000000020").mkdir(parents=True)
        (root / "ma-d" / "seed1" / "checkpoints" / "ckpt-000000020" / "COMPLETE").write_text("")
        (root / "ma-d" / "seed1" / "config.json").write_text("{}")
        (root / "ma-d" / "seed2").mkdir()  # died before its first checkpoint
        (root / "ma-d" / "seed2" / "config.json").write_text("{}")
        actions = [j.action for j in plan("ablation", "ma-d", "0-3", tmp_path, **TINY)]
        assert actions == ["skip", "resume", "train", "train"]

    def test_a_read_only_tree_of_finished_runs_plans_its_skips(self, tmp_path, monkeypatch):
        """Only a run that writes needs a writable folder: a finished archive was refused at
        planning. (``os.access`` stands in for ``chmod``, which root's tests ignore.)"""
        (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
        job.run_dir.mkdir(parents=True)
        (job.run_dir / "config.json").write_text(job.config.to_json())
        (job.run_dir / "summary.json").write_text("{}")
        monkeypatch.setattr(os, "access", lambda path, mode: False)
        assert [j.action for j in plan("ablation", "ma-d", "0", tmp_path, **TINY)] == ["skip"]
        with pytest.raises(ConfigError, match=r"a run's folder='.*seed1' is not writable"):
            plan("ablation", "ma-d", "0-1", tmp_path, **TINY)  # seed 1 would train

    def test_a_run_in_the_tree_under_another_label_is_its_own(self, tmp_path):
        """A label follows the overrides' order and the sweep's other methods: a rerun that
        added a method (the labels then name their keys) trained its finished runs again in
        a second folder. The tree's own folder of the same run is now used."""
        (job,) = plan("ablation", "ma-d:lr_actor=1e-3", "0", tmp_path, **TINY)
        assert job.label == "ma-d-0.001"
        _interrupt_at(job, 20)
        jobs = plan("ablation", "ma-d:lr_actor=1e-3,ma-d:lr_critic=1e-3", "0-1", tmp_path, **TINY)
        assert [(j.label, j.config.seed, j.action) for j in jobs] == [
            ("ma-d-0.001", 0, "resume"),  # the run already there
            # none yet: beside it (it went to "ma-d-lr_actor_0.001", which a report read as
            # another method, each of the two folders with part of its seeds)
            ("ma-d-0.001", 1, "train"),
            ("ma-d-lr_critic_0.001", 0, "train"),
            ("ma-d-lr_critic_0.001", 1, "train"),
        ]
        assert jobs[0].config.run_dir == str(tmp_path / "ablation" / "ma-d-0.001" / "seed0")
        assert jobs[1].config.run_dir == str(tmp_path / "ablation" / "ma-d-0.001" / "seed1")

    def test_a_new_seed_with_other_method_options_than_its_folder_is_refused(self, tmp_path):
        """A sweep's own options are not in its labels: a later sweep with aw_m=50 put its
        seeds in ace-d/ beside the default's, which a report then refused (runs spent)."""
        for method in ("ace-d", "ma-d"):
            (job,) = plan("ablation", method, "0", tmp_path, **TINY)
            job.run_dir.mkdir(parents=True)
            (job.run_dir / "config.json").write_text(job.config.to_json())
        with pytest.raises(
            ConfigError, match=r"ace-d/seed1 would run aw_m=50 beside seed0, which ran aw_m=100"
        ):
            plan("ablation", "ace-d", "1", tmp_path, aw_m=50, **TINY)
        plan("ablation", "ace-d", "1", tmp_path, aw_m=100, **TINY)  # the default spelt out
        (job,) = plan("ablation", "ace-d:aw_m=50", "1", tmp_path, **TINY)  # a folder of its own
        assert job.label == "ace-d-50"

    def test_a_seed_10000_from_one_in_the_tree_is_refused(self, tmp_path):
        (job,) = plan("ablation", "ma-d", "10003", tmp_path, **TINY)
        job.run_dir.mkdir(parents=True)
        (job.run_dir / "config.json").write_text(job.config.to_json())
        with pytest.raises(ConfigError, match=r"es/seed3: seed 10003 runs in this tree"):
            plan("ablation", "es", "3", tmp_path, **TINY)
        plan("ablation", "es", "4", tmp_path, **TINY)

    def test_a_run_of_the_defaults_is_the_run_of_their_values(self, tmp_path):
        """ace-d's folder (aw_mode None) is ace-d:aw_mode=robust's run: it was picked, then
        refused as 'started with other options (aw_mode: None -> 'robust')'."""
        (job,) = plan("ablation", "ace-d", "0", tmp_path, **TINY)
        _interrupt_at(job, 20)
        jobs = plan(
            "ablation", "ace-d:aw_mode=one_plus,ace-d:aw_mode=robust", "0", tmp_path, **TINY
        )
        assert [(j.label, j.action) for j in jobs] == [
            ("ace-d-one_plus", "train"),
            ("ace-d", "resume"),
        ]

    def test_a_run_of_another_schema_is_not_taken_for_this_one(self, tmp_path):
        (job,) = plan("ablation", "ma-d:lr_actor=1e-3", "0", tmp_path, **TINY)
        _interrupt_at(job, 20)
        path = job.run_dir / "config.json"
        saved = json.loads(path.read_text())
        saved["schema"]["num_cells"] = "list"  # as another version wrote it
        path.write_text(json.dumps(saved))
        jobs = plan("ablation", "ma-d:lr_actor=1e-3,ma-d:lr_critic=1e-3", "0", tmp_path, **TINY)
        assert (jobs[0].label, jobs[0].action) == ("ma-d-lr_actor_0.001", "train")

    def test_a_run_started_with_other_options_is_refused_not_skipped(self, tmp_path):
        """A rerun with another --episodes (or any option that changes what a run computes)
        would skip or resume runs that are not this sweep's; bookkeeping may differ."""
        (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
        job.run_dir.mkdir(parents=True)
        saved = dict(job.config.to_dict(), logger="wandb", wandb_group="other", progress=True)
        (job.run_dir / "config.json").write_text(json.dumps(saved))
        (job.run_dir / "summary.json").write_text("{}")
        assert [j.action for j in plan("ablation", "ma-d", "0", tmp_path, **TINY)] == ["skip"]
        with pytest.raises(ConfigError, match=r"other options \(episodes: 60 -> 120\).*delete it"):
            plan("ablation", "ma-d", "0", tmp_path, **{**TINY, "episodes": 120})
        with pytest.raises(ConfigError, match=r"num_cells: \[16, 16\] -> \[32, 32\]"):
            plan("ablation", "ma-d", "0", tmp_path, **{**TINY, "num_cells": (32, 32)})


def _interrupt_at(job, episode: int) -> None:
    """Run a sweep job in-process and stop it like SIGTERM would at ``episode``."""
    run = Run(job.config)
    original = run._record_episodes

    def stop_once(batch):
        out = original(batch)
        if run.episodes == episode:
            run._stop = signal.SIGTERM
        return out

    run._record_episodes = stop_once
    with pytest.raises(Exception, match="SIGTERM at episode"):
        run.run()


def _episodes(run_dir) -> list[int]:
    with open(run_dir / "metrics.csv") as f:
        return [int(r["episodes"]) for r in csv.DictReader(f)]


def test_local_sweep_runs_skips_and_resumes(tmp_path):
    jobs = plan("ablation", "ma-d,es", "0", tmp_path, **TINY)
    before, ran_at = torch.get_num_threads(), sweep_module.usable_cores() + 1
    torch.set_num_threads(ran_at)  # not the count the sweep gives its worker
    try:
        _interrupt_at(jobs[1], 40)  # es/seed0 stopped at episode 40
    finally:
        torch.set_num_threads(before)
    jobs = plan("ablation", "ma-d,es", "0", tmp_path, **TINY)
    assert [j.action for j in jobs] == ["train", "resume"]
    done = run_sweep(jobs, executor="local", workers=1)
    assert all(j.result["ok"] for j in done), [j.result.get("error") for j in done]
    for j in done:
        summary = json.loads((j.run_dir / "summary.json").read_text())
        assert summary["episodes"] == 60 and summary["changes"] == [{"phase": 1, "episode": 20}]
        assert _episodes(j.run_dir) == [10, 20, 30, 40, 50, 60]  # the resume continued the rows
        assert summary["peak_rss_mb"] > 100
        # what set its floating-point order: one worker gets every core this process may use,
        # and the resumed run goes on at the count it ran at (its floats an uninterrupted run's)
        platform = summary["platform"]
        threads = sweep_module.usable_cores() if j.action == "train" else ran_at
        assert platform["torch_threads"] == threads
        assert summary["platforms"] == [{"from_episode": 0, **platform}]
        assert platform["torch"] == torch.__version__ and platform["cpu_capability"]
    # one worker, yet each run had a process of its own (its memory returned when it ended)
    assert done[0].result["pid"] != done[1].result["pid"]
    again = plan("ablation", "ma-d,es", "0", tmp_path, **TINY)
    assert [j.action for j in again] == ["skip", "skip"]
    assert all(j.result == {"ok": True, "skipped": True} for j in run_sweep(again))


def test_a_resumed_run_takes_the_reruns_bookkeeping(tmp_path):
    """A rerun may change the bookkeeping (protocol.md): a resumed job kept the values its
    config.json had before, while the sweep's fresh jobs took the new ones."""
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    _interrupt_at(job, 40)
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY, keep_checkpoints=False)
    assert job.action == "resume"
    (done,) = run_sweep([job], executor="local", workers=1)
    assert done.result["ok"], done.result.get("error")
    assert not (job.run_dir / "checkpoints").exists()  # kept before
    assert json.loads((job.run_dir / "config.json").read_text())["keep_checkpoints"] is False
    with pytest.raises(ConfigError, match=r"bookkeeping: \['lr_actor'\] cannot be set"):
        Run.resume(job.run_dir, bookkeeping={"lr_actor": 0.5})


def test_prioritized_replay_without_the_extension_is_refused_only_where_it_would_run(
    tmp_path, monkeypatch
):
    """torchrl's C++ extension is what a ``per`` run needs on the machine that runs it: a
    local sweep that would train one is refused before any run starts, and one whose ``per``
    runs are finished (skipped) needs nothing."""
    from ace_torchrl import compat

    monkeypatch.setattr(compat, "HAS_TORCHRL_EXTENSION", False)
    jobs = plan("ablation", "ma-d,per", "0", tmp_path, **TINY)  # planning needs nothing
    assert [j.action for j in jobs] == ["train", "train"]
    with pytest.raises(ConfigError, match="method='per' uses prioritized replay"):
        run_sweep(jobs, workers=1)
    assert not any(j.run_dir.exists() for j in jobs)  # nothing ran, not even ma-d
    for job in jobs:  # both finished: the sweep only skips them
        job.run_dir.mkdir(parents=True)
        (job.run_dir / "config.json").write_text(json.dumps(job.config.to_dict()))
        (job.run_dir / "summary.json").write_text("{}")
    done = run_sweep(plan("ablation", "ma-d,per", "0", tmp_path, **TINY), workers=1)
    assert [j.result for j in done] == [{"ok": True, "skipped": True}] * 2


def test_a_sweep_without_episodes_skips_its_own_finished_runs(tmp_path):
    """config.json records the preset's episode count the run resolved to: a rerun of the
    same command (episodes=None) refused every started or finished run before."""
    options = {k: v for k, v in TINY.items() if k != "episodes"}
    (job,) = plan("ablation", "ma-d", "0", tmp_path, **options)
    assert job.config.episodes is None
    job.run_dir.mkdir(parents=True)
    saved = dict(job.config.to_dict(), episodes=30_000)  # what Run writes
    (job.run_dir / "config.json").write_text(json.dumps(saved))
    (job.run_dir / "summary.json").write_text("{}")
    assert [j.action for j in plan("ablation", "ma-d", "0", tmp_path, **options)] == ["skip"]
    with pytest.raises(ConfigError, match=r"episodes: 30000 -> 60"):
        plan("ablation", "ma-d", "0", tmp_path, **TINY)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_starts_no_queued_run_and_stops_the_running_ones(tmp_path, monkeypatch, signum):
    """SIGINT (Ctrl-C) or SIGTERM to the sweep: the queued runs never start, the running one
    is sent the same signal, and every job has a result. (SIGTERM used to kill the sweep
    alone: its workers went on as orphans holding their runs' locks.)"""
    monkeypatch.setattr(sweep_module, "_execute", sweep_stubs.seed0_ok_others_wait_for_sigint)
    real_wait = sweep_local.wait
    calls = []

    def signalling_wait(conns):
        calls.append(True)
        if len(calls) == 2:  # seed 0 is done, seed 1 runs: the signal once it waits
            sweep_stubs.wait_until((tmp_path / "ablation" / "ma-d" / "seed1" / "waiting").exists)
            if signum == signal.SIGINT:
                raise KeyboardInterrupt  # what Python's own SIGINT handler raises
            os.kill(os.getpid(), signum)
        return real_wait(conns)

    monkeypatch.setattr(sweep_local, "wait", signalling_wait)
    jobs = plan("ablation", "ma-d", "0-3", tmp_path, **TINY)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(sweep_module.SweepInterrupted) as stopped:
        run_sweep(jobs, executor="local", workers=1)
    assert stopped.value.signum == signum
    assert signal.getsignal(signal.SIGTERM) is before  # the sweep's own handler is gone
    results = [j.result for j in jobs]
    assert results[0]["ok"] and results[1] == {
        "ok": False,
        "error": f"Interrupted: stopped by {signal.Signals(signum).name}",
    }
    for r in results[2:]:
        assert r == {"ok": False, "error": "not started: the sweep was interrupted"}
    assert not (tmp_path / "ablation" / "ma-d" / "seed2").exists()


def test_an_error_of_the_sweeps_own_stops_its_runs_too(tmp_path, monkeypatch):
    """An error in the sweep process itself (not a run's): the running run gets SIGTERM and
    stops after a checkpoint, instead of going on as an orphan holding its lock."""
    monkeypatch.setattr(sweep_module, "_execute", sweep_stubs.seed0_ok_others_wait_for_sigint)
    real_wait = sweep_local.wait
    calls = []

    def failing_wait(conns):
        calls.append(True)
        if len(calls) == 2:
            sweep_stubs.wait_until((tmp_path / "ablation" / "ma-d" / "seed1" / "waiting").exists)
            raise RuntimeError("the sweep's own")
        return real_wait(conns)

    monkeypatch.setattr(sweep_local, "wait", failing_wait)
    jobs = plan("ablation", "ma-d", "0-2", tmp_path, **TINY)
    with pytest.raises(RuntimeError, match="the sweep's own"):
        run_sweep(jobs, executor="local", workers=1)
    assert jobs[1].result == {"ok": False, "error": "Interrupted: stopped by SIGTERM"}
    assert not jobs[2].result  # never started


@pytest.mark.parametrize(
    ("error", "status"),
    [(KeyboardInterrupt(), 130), (sweep_module.SweepInterrupted(signal.SIGTERM), 143)],
)
def test_cli_sweep_says_what_an_interrupt_left_and_exits_128_plus_the_signal(
    tmp_path, capsys, monkeypatch, error, status
):
    def interrupted(jobs, **_):
        jobs[0].result = {"ok": True, "summary": {}}
        jobs[1].result = {"ok": False, "error": "not started: the sweep was interrupted"}
        raise error

    monkeypatch.setattr(sweep_module, "run_sweep", interrupted)
    argv = ["sweep", "--preset", "ablation", "--methods", "ma-d", "--seeds", "0-1"]
    assert main([*argv, "--runs-dir", str(tmp_path)]) == status
    out = capsys.readouterr().out
    assert "ma-d/seed0: ok" in out and "ma-d/seed1: FAILED: not started" in out
    assert "sweep interrupted: rerun the same command to finish it" in out


def test_a_failing_run_does_not_stop_the_sweep(tmp_path):
    jobs = plan("ablation", "ma-d", "0-1", tmp_path, **TINY)
    jobs[0].run_dir.mkdir(parents=True)
    (jobs[0].run_dir / "config.json").write_text("{}")  # a resume of it will fail
    (jobs[0].run_dir / "checkpoints" / "ckpt-000000020").mkdir(parents=True)
    (jobs[0].run_dir / "checkpoints" / "ckpt-000000020" / "COMPLETE").write_text("")
    jobs = plan("ablation", "ma-d", "0-1", tmp_path, **TINY)
    done = run_sweep(jobs, executor="local", workers=1)
    assert not done[0].result["ok"] and done[0].result["error"]
    assert done[1].result["ok"] and (done[1].run_dir / "summary.json").exists()


def test_a_diverged_run_is_final_and_a_retried_job_gets_its_new_result(tmp_path, capsys):
    """A rerun resumed a diverged run (diverged.json: final, as a report lists it) to the same
    NaN every time, so the sweep never finished, and deleted its record alone (copied back,
    no checkpoints) to train it again. A job given to run_sweep again kept its old result."""
    options = {**TINY, "checkpoint_every": 10, "lr_actor": 1e38, "lr_critic": 1e38}  # NaN soon
    jobs = plan("ablation", "ma-d", "0", tmp_path, **options)
    jobs[0].result = {"ok": True, "stale": True}  # as a first try left it
    (job,) = run_sweep(jobs, workers=1)
    assert not job.result["ok"] and "became nan" in job.result["error"]
    assert (job.run_dir / "diverged.json").exists()
    args = ["sweep", "--preset", "ablation", "--methods", "ma-d", "--seeds", "0"]
    args += ["--runs-dir", str(tmp_path), "--episodes", "60", "--workers", "1"]
    args += [f"{k}={v}" for k, v in options.items() if k != "episodes"]
    args = [a.replace("(16, 16)", "16,16") for a in args]
    for again in ("`ace-torchrl resume", "delete its folder to train it again"):
        assert [j.action for j in plan("ablation", "ma-d", "0", tmp_path, **options)] == ["skip"]
        assert main(args) == 0
        out = capsys.readouterr().out
        assert "1 already finished" in out and "ma-d/seed0: skipped: diverged (" in out, out
        assert "at episode" in out and again in out
        if again.startswith("`"):  # its record alone, as export-records copies it back
            for name in os.listdir(job.run_dir):
                if name not in ("config.json", "metrics.csv", "diverged.json"):
                    path = job.run_dir / name
                    shutil.rmtree(path) if path.is_dir() else path.unlink()
    assert sorted(os.listdir(job.run_dir)) == ["config.json", "diverged.json", "metrics.csv"]


def test_a_dead_worker_does_not_lose_the_sweep(tmp_path, monkeypatch):
    """A worker killed mid-run (out of memory): its job's result says what happened, and the
    sweep returns instead of raising."""
    monkeypatch.setattr(sweep_module, "_execute", sweep_stubs.die)
    jobs = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    (done,) = run_sweep(jobs, executor="local", workers=1)
    assert done.result == {
        "ok": False,
        "error": "its worker process died (exit code 137; e.g. killed for memory): rerun the "
        "sweep to resume it from its last checkpoint",
    }


def test_a_dead_worker_fails_its_own_run_only(tmp_path, monkeypatch):
    """Seed 0's worker dies while seed 1 runs beside it: seeds 1 and 2 still end. (In one
    process pool, one dead worker broke the pool: the running run was terminated and the
    queued one never started, all three failed.)"""
    monkeypatch.setattr(sweep_module, "_execute", sweep_stubs.seed0_dies_others_ok)
    jobs = plan("ablation", "ma-d", "0-2", tmp_path, **TINY)
    done = run_sweep(jobs, executor="local", workers=2)
    assert not done[0].result["ok"] and "exit code 137" in done[0].result["error"]
    assert [j.result for j in done[1:]] == [{"ok": True, "summary": {}}] * 2


def test_a_second_signal_while_the_runs_stop_leaves_none_behind(tmp_path, monkeypatch):
    """A second SIGTERM while the sweep collected its stopping runs lost the run it was
    collecting: never reaped, its result empty."""
    monkeypatch.setattr(sweep_module, "_execute", sweep_stubs.stop_slowly_on_a_signal)
    real_wait = sweep_local.wait
    calls = []

    def signalling_wait(conns):
        calls.append(True)
        if len(calls) == 1:
            for seed in (0, 1):
                sweep_stubs.wait_until(
                    (tmp_path / "ablation" / "ma-d" / f"seed{seed}" / "waiting").exists
                )
            os.kill(os.getpid(), signal.SIGTERM)
        return real_wait(conns)

    real_finish = sweep_local._Slot.finish
    second = []

    def finish_with_a_second_signal(slot, interrupted=None):
        if interrupted is not None and not second:
            second.append(True)
            os.kill(os.getpid(), signal.SIGTERM)  # while the first run is being collected
        return real_finish(slot, interrupted)

    monkeypatch.setattr(sweep_local, "wait", signalling_wait)
    monkeypatch.setattr(sweep_local._Slot, "finish", finish_with_a_second_signal)
    jobs = plan("ablation", "ma-d", "0-1", tmp_path, **TINY)
    with pytest.raises(sweep_module.SweepInterrupted):
        run_sweep(jobs, executor="local", workers=2)
    assert [j.result for j in jobs] == [{"ok": False, "error": "Interrupted: stopped"}] * 2


def test_a_worker_killed_by_a_real_time_signal_fails_its_own_run(tmp_path, monkeypatch):
    """signal.Signals(40) raises ValueError: the sweep itself crashed on it."""
    monkeypatch.setattr(sweep_module, "_execute", sweep_stubs.killed_by_a_real_time_signal)
    (job,) = run_sweep(plan("ablation", "ma-d", "0", tmp_path, **TINY), workers=1)
    assert f"killed by signal {signal.SIGRTMIN + 5}" in job.result["error"]


def test_sweep_interrupted_pickles_and_names_its_signal():
    import pickle

    err = pickle.loads(pickle.dumps(sweep_module.SweepInterrupted(signal.SIGTERM)))
    assert err.signum == signal.SIGTERM and str(err) == "SIGTERM"
    assert isinstance(err, KeyboardInterrupt)


def test_a_worker_hit_while_starting_is_reported_so():
    assert sweep_local._died(-signal.SIGTERM, signal.SIGTERM) == {
        "ok": False,
        "error": "interrupted before it started (its process: killed by SIGTERM)",
    }


def test_a_worker_interrupted_after_its_checkpoint_says_a_rerun_resumes_it(tmp_path):
    """A second signal while a run stopped (its checkpoint written, its logger finishing)
    reached the worker as a KeyboardInterrupt, reported "interrupted before it started"."""
    from multiprocessing import Pipe

    (job,) = plan("ablation", "ma-d", "0", tmp_path, **TINY)

    def hit(action, config, threads):
        raise KeyboardInterrupt

    results, previous = [], signal.getsignal(signal.SIGTERM)
    try:
        for stopped in (False, True):
            if stopped:
                _interrupt_at(job, 20)  # a run that checkpointed and stopped
            recv, send = Pipe(duplex=False)
            sweep_local._worker(send, hit, job.action, job.config.to_dict(), 1)
            results.append(recv.recv()["error"])
    finally:  # (the worker sets its process's SIGTERM handler: this one is pytest's)
        signal.signal(signal.SIGTERM, previous)
    assert results[0] == "interrupted before it started (KeyboardInterrupt())"
    assert results[1].endswith("rerun the sweep to resume it from its last checkpoint")


def test_a_ray_address_ray_cannot_use_is_refused_naming_it(tmp_path, monkeypatch):
    """Ray's own ValueError or AuthenticationError came out as a traceback (exit 1)."""
    ray = pytest.importorskip("ray", reason="the ray extra is not installed")

    def refuse(**kwargs):
        raise ValueError(f"Invalid address format: {kwargs['address']}")

    monkeypatch.setattr(ray, "init", refuse)
    jobs = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    with pytest.raises(ConfigError, match=r"ray_address: Ray could not start or connect.*foo"):
        run_sweep(jobs, executor="ray", workers=1, ray_address="foo")


def test_ray_tasks_get_each_run_directory_as_the_planner_found_it(tmp_path, monkeypatch):
    """The default --runs-dir is relative ("runs"): its tasks were sent it so, and a cluster
    node's worker (whose working directory is its own) wrote the runs elsewhere."""
    import sys
    import types

    sent = []

    class Remote:
        def __init__(self, fn):
            self.fn = fn

        def remote(self, action, config, threads):
            sent.append(config["run_dir"])
            return {"ok": True}

    fake = types.SimpleNamespace(
        is_initialized=lambda: True,
        remote=lambda **kw: Remote,
        get=lambda ref: ref,
    )
    monkeypatch.setitem(sys.modules, "ray", fake)
    monkeypatch.chdir(tmp_path)
    jobs = plan("ablation", "ma-d", "0-1", "runs", **TINY)
    run_sweep(jobs, executor="ray", workers=1)
    assert sent == [str(tmp_path / "runs" / "ablation" / "ma-d" / f"seed{s}") for s in (0, 1)]


def test_ray_executor_on_tiny_runs(tmp_path):
    pytest.importorskip("ray", reason="the ray extra is not installed")
    jobs = plan("ablation", "ma-d,es", "0", tmp_path, **TINY)
    done = run_sweep(jobs, executor="ray", workers=1)
    assert all(j.result["ok"] for j in done), [j.result.get("error") for j in done]
    assert all((j.run_dir / "summary.json").exists() for j in done)
    # each in a worker process of its own (max_calls=1), as the local pool's: a reused one
    # handed the next run its peak RSS and whatever the last one set in its environment
    assert len({j.result["pid"] for j in done}) == 2
    assert [j.action for j in plan("ablation", "ma-d,es", "0", tmp_path, **TINY)] == [
        "skip",
        "skip",
    ]


def test_bad_executor_and_workers(tmp_path):
    jobs = plan("ablation", "ma-d", "0", tmp_path, **TINY)
    with pytest.raises(ConfigError, match="executor must be one of"):
        run_sweep(jobs, executor="dask")
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ConfigError, match="workers must be >= 1"):
            run_sweep(jobs, workers=bad)


@pytest.mark.parametrize(
    ("workers", "cores", "memory_mb", "expected"),
    [
        (None, 2, 24_000, (2, 1)),  # one worker per core, one torch thread each
        (None, 16, 24_000, (9, 1)),  # memory for 9 runs of RUN_MEMORY_MB
        (None, 16, 10_000, (4, 4)),  # the cores left over go to each run's threads
        (None, 4, 1_000, (1, 4)),  # at least one worker, however little memory
        (None, 3, None, (3, 1)),  # memory unknown: one per core
        (1, 8, 1_000, (1, 8)),  # an explicit count is taken as given
        (3, 8, 24_000, (3, 2)),
        (12, 8, 24_000, (12, 1)),
    ],
)
def test_resolve_workers(workers, cores, memory_mb, expected, monkeypatch):
    if memory_mb is None:  # what a system without /proc/meminfo reports
        monkeypatch.setattr(sweep_module, "available_memory_mb", lambda: None)
    assert RUN_MEMORY_MB == 2500
    assert resolve_workers(workers, cores=cores, memory_mb=memory_mb) == expected


def test_resolve_workers_reads_this_machine():
    cores, memory = sweep_module.usable_cores(), sweep_module.available_memory_mb()
    assert 1 <= cores <= (os.cpu_count() or 1)
    assert memory is None or memory > 0
    workers, threads = resolve_workers(None)
    assert 1 <= workers <= cores and threads == max(1, cores // workers)


def test_cli_sweep_then_report(tmp_path, capfd, monkeypatch):
    monkeypatch.delenv("RL_LOGGING_LEVEL", raising=False)  # torchrl's INFO default
    args = ["--episodes", "60", "--runs-dir", str(tmp_path), "num_envs=10", "batch_size=64"]
    args += ["buffer_size=5000", "learning_starts=300", "num_cells=16,16", "eval_episodes=8"]
    args += ["eval_every=10"]
    code = main(["sweep", "--preset", "ablation", "--methods", "ma-d", "--seeds", "0", *args])
    out, err = capfd.readouterr()  # the file descriptors: the spawned worker's lines too
    assert code == 0 and "1 runs, 0 already finished, 1 to run" in out and "ma-d/seed0: ok" in out
    # the workers and threads it chose (the available memory may move between two reads,
    # so the printed pair is checked against the rule, not against a second resolve)
    chosen = re.search(r"; (\d+) worker\(s\), (\d+) torch thread\(s\) each", out)
    assert chosen, out
    workers, threads = map(int, chosen.groups())
    assert 1 <= workers <= sweep_module.usable_cores()
    assert threads == max(1, sweep_module.usable_cores() // workers)
    assert "Initialized LazyTensorStorage" not in out + err
    assert main(["sweep", "--preset", "ablation", "--methods", "ma-d", "--seeds", "0", *args]) == 0
    assert "ma-d/seed0: skipped" in capfd.readouterr().out
    assert main(["report", str(tmp_path / "ablation"), "--out", str(tmp_path / "rep")]) == 0
    assert (tmp_path / "rep" / "summary.md").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--methods", "ma-d", "--seeds", "2-1"], "the range '2-1' is empty"),
        (["--methods", "ma-q", "--seeds", "0"], "'ma-q' is not a method"),
        (["--methods", "ma-d", "--seeds", "0", "batch_size=-1"], "batch_size"),
        (["--methods", "ma-d", "--seeds", "0", "--workers", "0"], "workers must be >= 1"),
        (
            ["--methods", "ma-d", "--seeds", "0", "seed=3"],
            "['seed'] given as an option of every run",
        ),
        (["--methods", "ma-d", "--seeds", "0", "run_dir=/tmp/x"], "run_dir: --runs-dir"),
        (["--methods", "ma-d:method=es", "--seeds", "0"], "an option of method 'ma-d-es'"),
        (["--methods", "ma-d", "--seeds", "0", "backend=mpe"], "use the --option form (--backend)"),
        (["--methods", "ma-d", "--seeds", "0", "logger=wandb"], "(--logger)"),
        (["--methods", "ma-d", "--seeds", "0", "episodes=60"], "(--episodes)"),
        # met plan()'s parameter of that name: a TypeError traceback (exit 1)
        (["--methods", "ma-d", "--seeds", "0", "preset=ablation"], "(--preset)"),
        # a method's own would silently beat the option
        (["--methods", "ma-d:episodes=120", "--seeds", "0"], "(--episodes)"),
        (["--methods", "ma-d,es:backend=mpe", "--seeds", "0"], "(--backend)"),
        (
            ["--methods", "ma-d", "--seeds", f"{2**32 - 10_000}"],
            "past the largest seed, 4294957295",
        ),
        # accepted and ignored before
        (["--methods", "ma-d", "--seeds", "0", "--ray-address", "x:1"], "add --executor ray"),
        # planned as runs before, then every worker failed on it (exit 1)
        (["--methods", "ma-d", "--seeds", "0", 'env_options={"bogus": true}'], "['bogus']"),
        # values make_tag_env refuses, and a buffer no machine here holds: each run's worker
        # refused them, one after the other (exit 1)
        (
            ["--methods", "ma-d", "--seeds", "0-1", 'env_options={"num_hunters": 0}'],
            "env_options: num_hunters must be an int >= 1, got 0",
        ),
        (
            ["--methods", "ma-d", "--seeds", "0", 'env_options={"mpe_faithful": "yes"}'],
            "env_options: mpe_faithful must be a bool or None",
        ),
        (["--methods", "ma-d", "--seeds", "0", "buffer_size=10000000000000"], "cannot fit in"),
    ],
)
def test_cli_sweep_refuses_bad_input(tmp_path, capsys, argv, message):
    code = main(["sweep", "--preset", "ablation", "--runs-dir", str(tmp_path), *argv])
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "ablation").exists()


def test_cli_sweep_refuses_a_runs_dir_that_is_a_file_before_anything_runs(tmp_path, capsys):
    """Each run failed on it before ("is not writable: Not a directory"), and the sweep
    exited 1 after starting them all."""
    blocker = tmp_path / "file"
    blocker.write_text("")
    for runs_dir in (blocker, blocker / "runs"):
        code = main(["sweep", "--preset", "ablation", "--methods", "ma-d", "--seeds", "0",
                     "--runs-dir", str(runs_dir)])  # fmt: skip
        assert code == 2
        assert f"cannot be a directory: {str(blocker)!r} is a file" in capsys.readouterr().err
    (tmp_path / "runs").mkdir()  # the preset's folder a file: planned, then every run failed
    (tmp_path / "runs" / "ablation").write_text("")
    code = main(["sweep", "--preset", "ablation", "--methods", "ma-d", "--seeds", "0",
                 "--runs-dir", str(tmp_path / "runs")])  # fmt: skip
    assert code == 2
    assert "a run's folder=" in capsys.readouterr().err


def test_cli_sweep_refuses_what_this_machine_lacks_before_its_plan_line(
    tmp_path, capsys, monkeypatch
):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    argv = ["sweep", "--preset", "ablation", "--methods", "ma-d", "--seeds", "0",
            "--runs-dir", str(tmp_path), "device=cuda"]  # fmt: skip
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert "device='cuda' was asked for" in err and "sweep:" not in out


def test_wandb_runs_of_a_sweep_share_a_group(tmp_path, monkeypatch):
    import ace_torchrl.experiments.runner as runner_module

    seen = []

    def record(kind, run_dir, exp_name, **kwargs):
        seen.append({"kind": kind, "name": exp_name, **kwargs})

    monkeypatch.setattr(runner_module, "make_logger", record)
    for job in plan("ablation", "ma-d,ace-d-auto", "3", tmp_path, logger="wandb", **TINY):
        Run(job.config)
    assert [(s["kind"], s["group"], s["job_type"], s["config"]["seed"]) for s in seen] == [
        ("wandb", "ablation", "ma-d", 3),
        ("wandb", "ablation", "ace-d-auto", 3),
    ]
