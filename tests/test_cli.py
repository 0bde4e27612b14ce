"""The ace-torchrl command line: a tiny run, and one-line refusals of bad input."""

from __future__ import annotations

import importlib.metadata as md
import json
import logging
import time

import pytest
import torch

from ace_torchrl.experiments.cli import main

TINY = [
    "--episodes",
    "60",
    "--num-envs",
    "10",
    "--no-progress",
    "batch_size=64",
    "buffer_size=5000",
    "learning_starts=300",
    "num_cells=16,16",
    "eval_episodes=8",
    "eval_every=20",
]


def test_console_script_is_installed():
    scripts = {e.name: e.value for e in md.entry_points(group="console_scripts")}
    assert scripts["ace-torchrl"] == "ace_torchrl._launch:main"


@pytest.mark.parametrize(
    ("interrupt", "code", "name"),
    [
        ("raise KeyboardInterrupt", 130, ""),
        # SIGTERM there killed the process silently (the CLI's handler was not yet set)
        ("os.kill(os.getpid(), signal.SIGTERM); time.sleep(30)", 143, " (SIGTERM)"),
    ],
)
def test_ctrl_c_while_the_cli_is_imported_is_one_line(tmp_path, interrupt, code, name):
    """The console script imported the CLI (torch, torchrl, the simulators: seconds) before
    any handler: a Ctrl-C then was a traceback. (A Ctrl-C stands in as the import raising
    KeyboardInterrupt, in a fresh process that has not imported it yet.)"""
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(
        f"""
        import os, signal, sys, time

        class CtrlC:  # the import of the CLI's package, interrupted
            def find_spec(self, name, path=None, target=None):
                if name == "ace_torchrl.experiments":
                    {interrupt}

        sys.meta_path.insert(0, CtrlC())
        from ace_torchrl._launch import main
        sys.exit(main(["train", "--preset", "ablation"]))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == code, out.stderr
    assert out.stderr.strip() == (
        f"ace-torchrl: interrupted{name} while starting, before anything was done; run the "
        "same command again"
    )


def test_train_writes_the_run_directory_and_prints_phases(tmp_path, capsys):
    run_dir = tmp_path / "run"
    code = main(
        [
            "train",
            "--preset",
            "ablation",
            "--method",
            "es",
            "--seed",
            "1",
            "--run-dir",
            str(run_dir),
            *TINY,
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert (
        "phase 0 (prey in lower-left box): 20 episodes" in out
        and "phase 1 (all random): 40 episodes" in out
    )
    assert "change to phase 1 at episode 20" in out
    summary = json.loads((run_dir / "summary.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    assert summary["seed"] == 1 and config["batch_size"] == 64 and config["num_cells"] == [16, 16]
    assert (run_dir / "metrics.csv").exists()


@pytest.mark.parametrize(
    "args, words",
    [
        (["gamma=1.5"], "gamma=1.5 is not allowed: a number in (0, 1]"),
        (["lr_actr=0.1"], "unknown config key 'lr_actr'; did you mean 'lr_actor'?"),
        (["batch_size=ten"], "batch_size='ten': expected int"),
        (
            ["batch_size=2000", "buffer_size=1000"],
            "batch_size=2000 is not allowed: at most buffer_size=1000",
        ),
        (["seed=3"], "use the --option form (--seed)"),
        (["progress=false"], "use the --option form (--no-progress)"),
        (["run_dir=/tmp/x"], "use the --option form (--run-dir)"),
        (["num_envs=7"], "use the --option form (--num-envs)"),
        (["checkpoint_every=-1"], "use the --option form (--checkpoint-every)"),
        (["tau"], "must look like key=value"),
        (["--episodes", "1"], "episodes=1 is not allowed"),
        (["--num-envs", "0"], "num_envs=0 is not allowed: an int >= 1"),
        (["aw_mode=softmax"], "aw_mode='softmax' is not allowed"),
        (["noise=brownian"], "noise='brownian' is not allowed"),
        (["--device", "tpu"], "device='tpu' is not allowed"),
        (["--device", "cuda:x"], "device='cuda:x' is not allowed"),
        (["lr_actor=inf"], "lr_actor=inf is not allowed: a finite number > 0"),
        (["noise_sigma_init=inf"], "noise_sigma_init=inf is not allowed"),
        (["max_grad_norm=inf"], "max_grad_norm=inf is not allowed"),
        (
            ["batch_size=64", "buffer_size=400", "learning_starts=500"],
            "learning_starts=500 is not allowed: at most buffer_size=400",
        ),
        (["wandb_project=a/b"], "wandb_project='a/b' is not allowed"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, args, words):
    run_dir = tmp_path / "run"
    code = main(["train", "--run-dir", str(run_dir), "--no-progress", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err.startswith("ace-torchrl: error:") and words in err and "\n" not in err
    assert not run_dir.exists()


@pytest.mark.parametrize(
    "args", [["--method", "maddpg"], ["--preset", "tag"], ["--backend", "gym"]]
)
def test_unknown_choices_exit_2(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", *args])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


@pytest.fixture
def torchrl_level():
    logger = logging.getLogger("torchrl")
    level = logger.level
    yield logger
    logger.setLevel(level)


def test_torchrl_info_lines_stay_off_the_console_and_warnings_stay_on(
    tmp_path, capfd, torchrl_level, monkeypatch
):
    monkeypatch.delenv("RL_LOGGING_LEVEL", raising=False)
    torchrl_level.setLevel(logging.INFO)
    assert main(["train", "--run-dir", str(tmp_path / "run"), *TINY]) == 0
    captured = capfd.readouterr()
    assert "Initialized LazyTensorStorage" not in captured.out + captured.err
    assert torchrl_level.isEnabledFor(logging.WARNING)
    assert not torchrl_level.isEnabledFor(logging.INFO)


def test_an_explicit_torchrl_logging_level_is_kept(tmp_path, torchrl_level, monkeypatch):
    monkeypatch.setenv("RL_LOGGING_LEVEL", "INFO")
    torchrl_level.setLevel(logging.INFO)
    assert main(["train", "--run-dir", str(tmp_path / "run"), *TINY]) == 0
    assert torchrl_level.isEnabledFor(logging.INFO)


def test_key_value_pairs_may_sit_between_options(tmp_path):
    """``train a=1 --seed 2 b=2``: every pair is read, wherever it sits among the options."""
    run_dir = tmp_path / "run"
    head, rest = TINY[:5], TINY[5:]  # --episodes 60 --num-envs 10 --no-progress | key=value ...
    argv = ["train", rest[0], "--run-dir", str(run_dir), *rest[1:3], "--seed", "2", *rest[3:]]
    assert main([*argv, *head]) == 0
    config = json.loads((run_dir / "config.json").read_text())
    assert config["seed"] == 2 and config["batch_size"] == 64 and config["num_cells"] == [16, 16]
    assert config["eval_every"] == 20 and config["episodes"] == 60


def test_an_env_error_is_not_blamed_on_env_options(tmp_path, capsys, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    code = main(["train", "--run-dir", str(tmp_path / "run"), "--device", "cuda", *TINY])
    err = capsys.readouterr().err
    assert code == 2 and "device='cuda' was asked for but CUDA is not available" in err
    assert "env_options" not in err
    # with env_options given, the device is still the field named (it was blamed on them)
    options = 'env_options={"mpe_faithful": true}'
    code = main(["train", "--run-dir", str(tmp_path / "r2"), "--device", "cuda", *TINY, options])
    err = capsys.readouterr().err
    assert code == 2 and "device='cuda' was asked for" in err and "env_options" not in err


def _train_argv(run_dir):
    return ["train", "--preset", "ablation", "--method", "es", "--run-dir", str(run_dir), *TINY]


def test_ctrl_c_while_a_run_is_built_is_one_line_and_the_same_command_runs(
    tmp_path, capsys, monkeypatch
):
    """Ctrl-C before a run's own handler is installed (its env being built): no traceback,
    exit 130, and the same command then trains the run from the start."""
    from ace_torchrl.experiments.runner import Run

    built = Run._make_env

    def interrupted(self, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(Run, "_make_env", interrupted)
    run_dir = tmp_path / "run"
    assert main(_train_argv(run_dir)) == 130
    err = capsys.readouterr().err
    assert err.strip() == (
        "ace-torchrl: interrupted: train stopped before training began; run the same command again"
    )
    monkeypatch.setattr(Run, "_make_env", built)
    assert main(_train_argv(run_dir)) == 0
    assert (run_dir / "summary.json").exists()


def test_sigterm_while_a_run_is_built_is_one_line_and_exit_143(tmp_path, capsys, monkeypatch):
    """SIGTERM before a run's own handler (its env being built) killed the process silently;
    it is now handled as Ctrl-C is there, and the CLI's handler is put back after."""
    import os
    import signal

    from ace_torchrl.experiments.runner import Run

    def terminated(self, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises here; a default SIGTERM would have killed pytest
        raise AssertionError("SIGTERM was not handled")

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(Run, "_make_env", terminated)
    run_dir = tmp_path / "run"
    assert main(_train_argv(run_dir)) == 143
    err = capsys.readouterr().err
    assert err.strip() == (
        "ace-torchrl: interrupted (SIGTERM): train stopped before training began; run the same "
        "command again"
    )
    assert signal.getsignal(signal.SIGTERM) is before
    monkeypatch.undo()
    assert main(_train_argv(run_dir)) == 0 and (run_dir / "summary.json").exists()


@pytest.mark.parametrize("sigterm", [False, True])
def test_ctrl_c_after_a_run_finished_says_so(tmp_path, capsys, monkeypatch, sigterm):
    import os
    import signal

    from ace_torchrl.experiments.runner import Run

    finish = Run.run

    def then_ctrl_c(self):  # e.g. while wandb uploads in logger.finish()
        finish(self)
        if sigterm:  # the CLI's handler is back once the run's are restored
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        raise KeyboardInterrupt

    monkeypatch.setattr(Run, "run", then_ctrl_c)
    run_dir = tmp_path / "run"
    assert main(_train_argv(run_dir)) == (143 if sigterm else 130)
    err = capsys.readouterr().err
    named = " (SIGTERM)" if sigterm else ""
    assert f"interrupted{named} after the run finished; its records are in {run_dir}" in err
    assert (run_dir / "summary.json").exists()


@pytest.mark.parametrize(
    ("command", "target", "words"),
    [
        (
            ["report", "RUNS"],
            "ace_torchrl.experiments.report.runs.load_runs",
            "report was complete",
        ),
        (
            [
                "sweep",
                "--preset",
                "ablation",
                "--methods",
                "es",
                "--seeds",
                "0",
                "--runs-dir",
                "RUNS",
            ],
            "ace_torchrl.experiments.sweep.plan",
            "sweep stopped (a rerun skips the runs it finished)",
        ),
    ],
)
def test_ctrl_c_in_a_report_or_a_sweeps_plan_is_one_line(
    tmp_path, capsys, monkeypatch, command, target, words
):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(target, interrupted)
    runs = tmp_path / "runs"
    runs.mkdir()
    argv = [str(runs) if a == "RUNS" else a for a in command]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert err.startswith("ace-torchrl: interrupted: ") and words in err
    assert "Traceback" not in err and err.count("\n") == 1


def test_ctrl_c_after_a_checkpoint_says_resume(tmp_path, capsys, monkeypatch, recwarn):
    """A second Ctrl-C while a stopped run cleans up (or any KeyboardInterrupt out of the loop
    once a checkpoint exists) said "before training began; run the same command again",
    which a rerun then refused: the directory holds a run to resume."""
    from ace_torchrl.experiments.runner import Run

    def interrupted(self, elapsed):
        raise KeyboardInterrupt

    monkeypatch.setattr(Run, "_summary", interrupted)  # after the loop's checkpoints
    run_dir = tmp_path / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)
    try:
        assert main([*_train_argv(run_dir), "--checkpoint-every", "20"]) == 130
    finally:
        torch.set_num_threads(threads)
    err = capsys.readouterr().err
    assert err.strip() == f"ace-torchrl: interrupted; resume with: ace-torchrl resume {run_dir}"
    monkeypatch.undo()
    try:
        assert main(["resume", str(run_dir)]) == 0 and (run_dir / "summary.json").exists()
        # at the count the run ran at, not this process's: the floats of an uninterrupted run
        assert torch.get_num_threads() == threads + 1
    finally:
        torch.set_num_threads(threads)
    assert f"ace-torchrl: resuming at {threads + 1} torch thread(s), the count the run ran at " in (
        capsys.readouterr().err
    )
    stretches = json.loads((run_dir / "summary.json").read_text())["platforms"]
    assert [(p["from_episode"], p["torch_threads"]) for p in stretches] == [(0, threads + 1)]
    assert not [w for w in recwarn if "another platform" in str(w.message)]


def test_resume_threads_chooses_another_count_and_says_what_it_costs(tmp_path, capsys, monkeypatch):
    from ace_torchrl.experiments.runner import Run

    def interrupted(self, elapsed):
        raise KeyboardInterrupt

    run_dir = tmp_path / "run"
    assert main(["resume", str(run_dir), "--threads", "0"]) == 2
    assert capsys.readouterr().err == "ace-torchrl: error: --threads must be at least 1 (got 0)\n"
    monkeypatch.setattr(Run, "_summary", interrupted)
    assert main([*_train_argv(run_dir), "--checkpoint-every", "20"]) == 130
    monkeypatch.undo()
    threads = torch.get_num_threads()
    try:
        with pytest.warns(UserWarning, match=rf"torch_threads: {threads} -> {threads + 1}"):
            assert main(["resume", str(run_dir), "--threads", str(threads + 1)]) == 0
    finally:
        torch.set_num_threads(threads)
    stretches = json.loads((run_dir / "summary.json").read_text())["platforms"]
    assert [p["torch_threads"] for p in stretches] == [threads, threads + 1]


def test_a_signal_while_the_records_are_opened_stops_after_a_checkpoint(
    tmp_path, capsys, monkeypatch
):
    """The handlers were installed after metrics.csv was opened: a Ctrl-C there left records
    and no checkpoint, and neither a rerun nor a resume would take the directory."""
    import os
    import signal

    from ace_torchrl.experiments import runner

    opened = runner.open_metrics

    def ctrl_c_then_open(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        return opened(*args, **kwargs)

    monkeypatch.setattr(runner, "open_metrics", ctrl_c_then_open)
    run_dir = tmp_path / "run"
    assert main(_train_argv(run_dir)) == 130
    assert f"resume with: ace-torchrl resume {run_dir}" in capsys.readouterr().err
    monkeypatch.undo()
    assert main(["resume", str(run_dir)]) == 0 and (run_dir / "summary.json").exists()
