"""The runner: every method on both backends, change actions, run directory, evaluation."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest
import torch
from conftest import tiny_config

from ace_torchrl.experiments import (
    METHODS,
    ConfigError,
    Run,
    TrainConfig,
    get_method,
    register,
)
from ace_torchrl.experiments.methods import Method
from ace_torchrl.experiments.runner import METRIC_COLUMNS, TrainingError


def tiny(tmp_path, **overrides) -> TrainConfig:
    """60 ablation episodes (change at 20) with 10 worlds: a whole run in ~2 s."""
    return tiny_config(tmp_path / "run", **overrides)


def rows(run_dir) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_runs_on_both_backends(tmp_path, backend, method):
    result = Run(tiny(tmp_path, method=method, backend=backend)).run()
    s = result.summary
    assert s["changes"] == [{"phase": 1, "episode": 20}]
    assert [p["episodes"] for p in s["phases"]] == [20, 40]
    assert s["updates"] > 0 and s["env_steps"] == 60 * 25
    assert set(s["final_eval"]) == {"TT", "TR", "RT", "RR"}
    table = rows(result.run_dir)
    assert [int(r["episodes"]) for r in table] == list(range(10, 61, 10))
    assert [int(r["phase"]) for r in table] == [0, 0, 1, 1, 1, 1]
    config = json.loads((result.run_dir / "config.json").read_text())
    assert config["method"] == method and config["episodes"] == 60
    assert config["resolved_schedule"] == {"num_episodes": 60, "change_episodes": [20]}
    read = METHODS[method]  # the options the method read, resolved (none of them None)
    settings = config["resolved_settings"]
    assert ("aw_mode" in settings) == read.adaptive_weighting
    assert ("es_min_window" in settings) == (read.sampler == "screened")
    assert ("per_beta" in settings) == (read.sampler == "per")
    assert None not in settings.values()


def test_method_actions_are_visible_in_the_metrics(tmp_path):
    table = rows(Run(tiny(tmp_path, method="ace-d")).run().run_dir)
    # the change fires at the end of the 2nd iteration (its batch was still phase 0); rows
    # show the state at the end of their iteration
    assert [r["phase"] for r in table[:3]] == ["0", "0", "1"]
    assert [r["es_screening"] for r in table[:3]] == ["0", "1", "1"]
    assert [r["aw_active"] for r in table[:3]] == ["0", "1", "1"]
    assert [int(r["es_window"]) for r in table[:3]] == [0, 0, 10 * 25]
    plain = rows(Run(tiny(tmp_path / "b", method="ma-d")).run().run_dir)
    assert plain[3]["es_screening"] == "" and plain[3]["aw_active"] == ""


def test_ma_s_really_reinitialises_at_the_change(tmp_path):
    run = Run(tiny(tmp_path, method="ma-s", episodes=120, learning_starts=200))
    seen = {}

    def before(phase, episodes):
        seen["params"] = [
            p.detach().clone() for p in run.agent.actor_params + run.agent.critic_params
        ]
        seen["buffer"] = len(run.buffer)
        seen["opt_state"] = len(run.agent.optimizer.state)

    def after(phase, episodes):
        fresh = run.agent.actor_params + run.agent.critic_params
        seen["changed"] = all(
            (a - b).abs().max() > 0 for a, b in zip(fresh, seen["params"], strict=True)
        )
        seen["buffer_after"] = len(run.buffer)
        seen["opt_after"] = len(run.agent.optimizer.state)
        seen["sigma"] = float(run.noise[0].sigma)

    run.hook.callbacks.insert(0, before)
    run.hook.callbacks.append(after)
    run.run()
    assert seen["buffer"] > 0 and seen["buffer_after"] == 0
    assert seen["opt_state"] > 0 and seen["opt_after"] == 0
    assert seen["changed"]
    assert seen["sigma"] == pytest.approx(run.config.noise_sigma_init)


def test_per_really_uses_priorities(tmp_path):
    run = Run(tiny(tmp_path, method="per"))
    run.run()
    sampler = run.buffer._sampler
    n = len(run.buffer)
    priorities = torch.tensor([sampler._sum_tree[i] for i in range(n)])
    assert priorities.std() > 0  # updated from TD errors, not the uniform default
    assert run.agent.ddpg.use_prioritized_weights is True


def test_the_critics_see_every_agent(tmp_path):
    run = Run(tiny(tmp_path))
    assert run.agent.critic.layout.critic_in_features == 150  # 3*24 + 3*22 obs + 6*2 actions


def test_evaluation_every_n_episodes(tmp_path):
    table = rows(Run(tiny(tmp_path, eval_every=20)).run().run_dir)
    evaluated = [(r["episodes"], r["phase"]) for r in table if r["eval_TT_hunters"]]
    # the point at the change (episode 20) is evaluated in the phase just played (0)
    assert evaluated == [("20", "0"), ("40", "1"), ("60", "1")]
    assert set(METRIC_COLUMNS) == set(table[0])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(eval_every=15), "eval_every=15 is not a multiple of num_envs=10"),
        (dict(eval_every=30), "eval_every=30 does not divide the segment of episodes 0-20"),
        (dict(episodes=65), "episodes=65 is not a multiple of num_envs=10"),
        (dict(episodes=70), "the change at episode 23 .* is not a multiple of num_envs=10"),
    ],
)
def test_off_grid_episodes_are_refused_before_training(tmp_path, overrides, message):
    with pytest.raises(ConfigError, match=message):
        Run(tiny(tmp_path / "run", **overrides))
    assert not (tmp_path / "run").exists()


def test_a_new_method_is_one_entry(tmp_path):
    name = "es-fresh-noise"
    if name not in METHODS:
        register(
            Method(
                name,
                "ES with the noise restarted",
                sampler="screened",
                on_change=("mark_change", "reset_noise"),
            )
        )
    result = Run(tiny(tmp_path, method=name)).run()
    assert result.summary["method"] == name
    assert get_method(name).on_change == ("mark_change", "reset_noise")
    with pytest.raises(ValueError, match="already registered"):
        register(Method(name, "again"))
    with pytest.raises(ValueError, match="mark_change needs sampler='screened'"):
        Method("bad", "x", on_change=("mark_change",))


def test_a_buffer_that_cannot_fit_in_memory_is_refused_before_anything_is_written(tmp_path):
    """The storage is allocated at the first transition: buffer_size=1e8 failed there, with
    a traceback, after the run directory (config.json, metrics.csv) had been written."""
    with pytest.raises(ConfigError, match=r"buffer_size=1000000000000 cannot fit in this"):
        Run(tiny(tmp_path, buffer_size=10**12))
    assert not (tmp_path / "run").exists()


def test_refuses_to_overwrite_a_run(tmp_path, monkeypatch):
    Run(tiny(tmp_path)).run()

    def no_env(self, **kwargs):
        raise AssertionError("the env was built for a run that is refused")

    monkeypatch.setattr(Run, "_make_env", no_env)  # refused before any build
    with pytest.raises(ValueError, match="already holds a run"):
        Run(tiny(tmp_path))


def test_same_seed_same_run(tmp_path):
    a = Run(tiny(tmp_path / "a", seed=3)).run().summary
    b = Run(tiny(tmp_path / "b", seed=3)).run().summary
    for key in ("phases", "final_eval", "updates"):
        assert a[key] == b[key] or (
            key == "phases"
            and [{k: v for k, v in p.items() if k != "wall_s"} for p in a[key]]
            == [{k: v for k, v in p.items() if k != "wall_s"} for p in b[key]]
        )


def test_ornstein_uhlenbeck_noise_option(tmp_path):
    run = Run(tiny(tmp_path, noise="ou", method="ma-d"))
    assert type(run.noise[0]).__name__ == "OrnsteinUhlenbeckProcessModule"
    result = run.run()
    assert result.summary["updates"] > 0
    sigma = [float(r["noise_sigma"]) for r in rows(result.run_dir)]
    assert sigma == sorted(sigma, reverse=True) and sigma[0] > sigma[-1]  # annealed


def test_wandb_goes_offline_by_itself(tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.delenv("WANDB_SILENT", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc credentials
    import time

    start = time.perf_counter()
    result = Run(tiny(tmp_path, logger="wandb", method="ma-d")).run()
    assert time.perf_counter() - start < 120
    offline = list((result.run_dir / "wandb").glob("offline-run-*"))
    assert offline, list(result.run_dir.iterdir())
    assert (result.run_dir / "metrics.csv").exists()
    assert "WANDB_MODE" not in os.environ and "WANDB_SILENT" not in os.environ


def test_an_offline_run_leaves_the_rest_of_the_process_as_it_was(tmp_path):
    """Going offline set WANDB_MODE (TorchRL's offline WandbLogger: "dryrun"), which wandb's
    process-wide settings take in at their first setup: every later run of the process, and
    the user's own wandb.init after it, was offline. (A fresh process: those settings are
    made once per process.)"""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(
        f"""
        import os, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from conftest import tiny_config
        from ace_torchrl.experiments import Run
        Run(tiny_config({str(tmp_path / "run")!r}, logger="wandb", method="ma-d")).run()
        from wandb.sdk import wandb_setup
        print("MODE", os.environ.get("WANDB_MODE"), wandb_setup.singleton().settings.mode)
        """
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env["HOME"] = str(tmp_path)  # no credentials: the run logs offline
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert list((tmp_path / "run" / "wandb").glob("offline-run-*"))  # this run: offline
    assert "MODE None online" in out.stdout, out.stdout  # the process: as it was


def test_wandb_disabled_by_the_user_writes_no_wandb_files(tmp_path, monkeypatch):
    """WANDB_MODE=disabled was overwritten with "offline" (for every later run in the
    process too), and the run wrote an offline wandb run anyway."""
    monkeypatch.setenv("WANDB_MODE", "disabled")
    result = Run(tiny(tmp_path, logger="wandb", method="ma-d")).run()
    assert not (result.run_dir / "wandb").exists() and (result.run_dir / "metrics.csv").exists()
    assert os.environ["WANDB_MODE"] == "disabled"


def test_wandb_online_dials_a_self_hosted_servers_own_port(tmp_path, monkeypatch):
    """WANDB_BASE_URL=http://host:port was read as host "host:port" on port 443: offline."""
    import socket

    from ace_torchrl.experiments.recording import wandb_online

    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        monkeypatch.setenv("WANDB_BASE_URL", f"http://127.0.0.1:{port}")
        assert not wandb_online()  # no credentials
        (tmp_path / ".netrc").write_text("machine 127.0.0.1\n  login user\n  password k\n")
        assert wandb_online()  # `wandb login --host` wrote this server's host
    assert not wandb_online(timeout=0.5)  # nothing answers now


def test_a_wandb_that_cannot_start_never_stops_the_run(tmp_path, monkeypatch):
    """WandbLogger's wandb.init raised out of Run() before (after its 60 s timeout)."""
    import ace_torchrl.compat as compat
    import ace_torchrl.experiments.recording as recording

    started = []

    class Unreachable:
        def __init__(self, exp_name, *, offline, settings, **kwargs):
            started.append(offline or settings.mode == "offline")  # (the run's own mode)
            raise RuntimeError("CommError: Failed to get resume status")

    monkeypatch.setattr(recording, "wandb_online", lambda: True)
    monkeypatch.setattr(compat, "WandbLogger", Unreachable)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    result = Run(tiny(tmp_path, logger="wandb", method="ma-d")).run()
    assert started == [False, True]  # online, then offline, then metrics.csv alone
    assert result.summary["episodes"] > 0 and (result.run_dir / "metrics.csv").exists()


def test_tensorboard_logger_or_a_clear_error(tmp_path):
    import importlib.util

    from ace_torchrl.experiments import ConfigError

    if importlib.util.find_spec("tensorboard") is None:
        with pytest.raises(ConfigError, match="pip install tensorboard"):
            Run(tiny(tmp_path, logger="tensorboard"))
        assert not (tmp_path / "run").exists()
    else:
        result = Run(tiny(tmp_path, logger="tensorboard")).run()
        assert any((result.run_dir / "tensorboard").rglob("events.out.tfevents*"))


class _AlarmAt:
    """A stand-in change detector that raises one alarm at a given episode."""

    def __init__(self, run, episode):
        self.run, self.episode = run, episode

    def update(self, value):
        return self.run.episodes == self.episode

    def reset(self):
        pass

    def state_dict(self):
        return {}


def test_ace_d_auto_acts_on_its_detector_not_on_the_schedule(tmp_path):
    run = Run(tiny(tmp_path, method="ace-d-auto"))
    run._change_detectors = {"hunters": _AlarmAt(run, 40), "prey": _AlarmAt(run, -1)}
    summary = run.run().summary
    table = rows(run.run_dir)
    assert summary["changes"] == [{"phase": 1, "episode": 20}]  # the env still changed at 20
    assert summary["detections"] == [40]
    # nothing happened at the real change; screening and AW start at the alarm
    assert [r["es_screening"] for r in table] == ["0", "0", "0", "1", "1", "1"]
    assert [r["aw_active"] for r in table] == ["0", "0", "0", "1", "1", "1"]
    # the batch that raised the alarm is post-change evidence: it opens the window
    assert [int(r["es_window"]) for r in table[3:5]] == [10 * 25, 20 * 25]


def test_ace_d_auto_with_its_real_detector_on_a_quiet_stream(tmp_path):
    summary = Run(tiny(tmp_path, method="ace-d-auto")).run().summary
    # 6 batches cannot fill the detector's 8-batch window: no alarm, so no change actions
    assert summary["detections"] == []
    assert {r["es_screening"] for r in rows(tmp_path / "run")} == {"0"}


class _Converged:
    def __init__(self, run, after):
        self.run, self.after = run, after

    @property
    def converged(self):
        return self.run.episodes >= self.after

    def update(self, episode, value):
        pass

    def reset(self, episode):
        pass

    def state_dict(self):
        return {}


@pytest.mark.parametrize("aw_stop", [None, "never"])  # None: "steady"
def test_aw_switches_off_once_both_teams_settle(tmp_path, aw_stop):
    run = Run(tiny(tmp_path, method="aw", episodes=120, aw_stop=aw_stop))
    # the change is at 40; the hunters settle at 50, the prey at 80: AW stops at the later
    run._aw_detectors = {"hunters": _Converged(run, 50), "prey": _Converged(run, 80)}
    run.run()
    got = "".join(r["aw_active"] for r in rows(run.run_dir))  # a row every 10 episodes
    assert got == ("000111111111" if aw_stop == "never" else "000111100000")


def test_aw_stop_is_refused_without_aw(tmp_path):
    with pytest.raises(ConfigError, match="aw_stop"):
        Run(tiny(tmp_path, method="ma-d", aw_stop="steady"))
    with pytest.raises(ConfigError, match="aw_stop"):
        Run(tiny(tmp_path, method="aw", aw_stop="sometimes"))


@pytest.mark.parametrize("aw_reward", ["step", "return_to_go", "episode_return"])
def test_aw_weighs_by_the_chosen_rew_i_and_logs_its_weights(tmp_path, aw_reward):
    run = Run(tiny(tmp_path, method="ace-d", aw_reward=aw_reward, aw_stop="never"))
    assert run.agent.aw.tensor_keys.reward == (
        "joint",
        {"step": "reward"}.get(aw_reward, aw_reward),
    )
    assert {b.reward for b in run.agent.aw.benchmark.benchmarks.values()} == {aw_reward}
    table = rows(run.run().run_dir)
    after = [
        r for r in table if r["phase"] == "1" and r["aw_weight_q50_hunters"] not in ("", "nan")
    ]
    assert after, "AW weights are logged per team once a benchmark exists"
    for r in after:
        for team in ("hunters", "prey"):
            q05, q50, q95 = (float(r[f"aw_weight_{q}_{team}"]) for q in ("q05", "q50", "q95"))
            assert 0 <= q05 <= q50 <= q95 <= 2  # the default mode never reverses a gradient
    sample = run.buffer.sample(8)
    if aw_reward != "step":  # stored at collection time, through the buffer
        assert torch.isfinite(sample.get(("next", "joint", aw_reward))).all()


def test_the_reward_setting_reaches_the_env(tmp_path):
    sparse = Run(tiny(tmp_path / "a", method="ma-d", reward="sparse"))
    shaped = Run(tiny(tmp_path / "b", method="ma-d"))
    assert shaped.config.reward == "shaped"
    assert not sparse.env.scenario.shape_adversary_rew and shaped.env.scenario.shape_adversary_rew
    assert shaped.env.scenario.shape_agent_rew


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc")
def test_a_runs_peak_memory_is_its_own_not_its_parents():
    """ru_maxrss carries the peak of the process a run was started from across exec (Linux):
    a paper-scale run started by the benchmark (1.3 GB) read at least 1.3 GB."""
    import subprocess
    import sys

    import numpy as np

    big = np.ones(200_000_000)  # 1.6 GB touched, then freed: this process's peak
    del big
    code = (
        "import resource; from ace_torchrl.experiments.run_records import peak_rss_mb; "
        "print(peak_rss_mb(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    own, inherited = map(float, out.stdout.split())
    assert inherited > 1500  # the parent's peak, carried over
    assert 10 < own < inherited - 500  # the child's own


@pytest.mark.parametrize("url", ["http://localhost:notaport", "http://[::1", "https://h:99999"])
def test_a_malformed_wandb_base_url_is_offline_not_a_crash(url, monkeypatch):
    """``urlsplit(...).port`` raised ValueError while the run was built: a traceback."""
    from ace_torchrl.experiments.recording import wandb_online

    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setenv("WANDB_API_KEY", "k")
    monkeypatch.setenv("WANDB_BASE_URL", url)
    assert wandb_online(timeout=0.5) is False


def test_the_config_reaches_a_logger_as_scalars_and_a_failure_there_spares_the_metrics():
    """TensorBoard's add_hparams takes scalars and strings only: num_cells (a list) and
    env_options (a dict) raised, and the failure silenced every metric after it."""
    from ace_torchrl.experiments import TrainConfig
    from ace_torchrl.experiments.recording import SafeLogger

    class AddHparams:  # as torch.utils.tensorboard's SummaryWriter.add_hparams checks them
        def __init__(self):
            self.hparams, self.metrics = None, []

        def log_hparams(self, cfg):
            for k, v in cfg.items():
                if v is not None and not isinstance(v, (bool, int, float, str, torch.Tensor)):
                    raise ValueError(f"{k}: value should be one of int, float, str, bool")
            self.hparams = cfg

        def log_metrics(self, metrics, step=None):
            self.metrics.append((dict(metrics), step))

    inner = AddHparams()
    logger = SafeLogger(inner)
    cfg = TrainConfig(preset="ablation", method="ma-d", env_options={"mpe_faithful": True})
    logger.log_hparams(cfg.to_dict())
    assert json.loads(inner.hparams["num_cells"]) == list(cfg.num_cells)
    assert json.loads(inner.hparams["env_options"]) == {"mpe_faithful": True}
    assert inner.hparams["seed"] == cfg.seed and inner.hparams["wandb_group"] is None

    class Wandb(AddHparams):  # keeps lists and dicts: given them as they are
        def log_hparams(self, cfg):
            self.hparams = cfg

    structured = Wandb()
    SafeLogger(structured).log_hparams(cfg.to_dict())
    assert structured.hparams["num_cells"] == cfg.to_dict()["num_cells"]  # a list
    assert structured.hparams["env_options"] == {"mpe_faithful": True}

    def refuses(cfg):
        raise RuntimeError("no hparams here")

    inner.log_hparams = refuses
    logger.log_hparams(cfg.to_dict())  # a warning, no more
    logger.log_metrics({"train/a": 1.0}, step=10)
    assert inner.metrics == [({"train/a": 1.0}, 10)]


def test_a_metrics_tail_cut_by_a_crash_is_no_step_and_a_damaged_file_lets_go(tmp_path, monkeypatch):
    """A resume noted the steps of the rows it dropped with int(): a NUL tail (a power loss)
    raised ValueError, every time, and the run directory's lock was never released."""
    from ace_torchrl.experiments import runner
    from ace_torchrl.experiments.recording import open_metrics

    run_dir = tmp_path / "rows"
    run_dir.mkdir()
    with open(run_dir / "metrics.csv", "wb") as f:
        f.write(b"episodes,x\n10,1\n20,2\n30,3\n" + b"\0" * 16)
    metrics, through = open_metrics(run_dir, ["episodes", "x"], 1, {"logger": "csv"})
    metrics.close()
    assert through == 30  # the rows' own steps; the tail is none
    assert (run_dir / "metrics.csv").read_text().splitlines() == ["episodes,x", "10,1"]

    def damaged(*args, **kwargs):
        raise ValueError("a file damaged past parsing")

    run = Run(tiny(tmp_path / "damaged"))
    monkeypatch.setattr(runner, "open_metrics", damaged)
    with pytest.raises(TrainingError, match=r"could not open metrics.csv \(ValueError: a file"):
        run.run()
    monkeypatch.undo()
    assert Run(tiny(tmp_path / "damaged")).run().summary["episodes"] > 0  # lock released


def test_a_wandb_group_on_a_resume_is_the_same_destination(tmp_path):
    """wandb finds a run by project and id: a resume that set the group (as a sweep's rerun
    may) reset the mark, and the replayed steps were sent twice."""
    from ace_torchrl.experiments import TrainConfig
    from ace_torchrl.experiments.recording import log_destination, logged_through

    cfg = TrainConfig(preset="ablation", method="ma-d", logger="wandb")
    assert logged_through(tmp_path, log_destination(cfg), [30, 40]) == 40
    grouped = cfg.replace(wandb_group="ablation")
    assert logged_through(tmp_path, log_destination(grouped), [30]) == 40
    # a mark written before the group left the destination (2026-12-25) is kept too
    (tmp_path / "logged_through.json").write_text(
        json.dumps({"destination": {**log_destination(cfg), "group": None}, "through": 40})
    )
    assert logged_through(tmp_path, log_destination(grouped), [30]) == 40
    elsewhere = cfg.replace(wandb_project="other")
    assert logged_through(tmp_path, log_destination(elsewhere), [30]) is None  # has none


class _RunLog:
    """A logger's experiment that records how its run ended (wandb's ``finish``)."""

    def __init__(self):
        self.exit_codes = []

    def finish(self, exit_code=None):
        self.exit_codes.append(exit_code)


class _StandInLogger:
    """A TorchRL logger that drops what it is given, around ``experiment``."""

    def __init__(self, experiment):
        self.experiment = experiment

    def log_metrics(self, metrics, step=None):
        pass

    def log_scalar(self, name, value, step=None):
        pass

    def log_hparams(self, cfg):
        pass


def _logging_to(monkeypatch, experiment):
    """Runs built from here log to a stand-in around ``experiment``."""
    from ace_torchrl.experiments import runner
    from ace_torchrl.experiments.recording import SafeLogger

    monkeypatch.setattr(
        runner, "make_logger", lambda *a, **k: SafeLogger(_StandInLogger(experiment))
    )


def _logged(monkeypatch, tmp_path, **overrides):
    """A tiny run whose logger records how it ended; its experiment, and its collector's
    shutdowns."""
    experiment = _RunLog()
    _logging_to(monkeypatch, experiment)
    run = Run(tiny(tmp_path, logger="wandb", method="ma-d", **overrides))
    monkeypatch.undo()
    closed = []
    shutdown = run.collector.shutdown
    run.collector.shutdown = lambda *a, **k: (closed.append(True), shutdown(*a, **k))[1]
    return run, experiment, closed


def test_a_failed_run_ends_its_logger_failed_and_lets_go_of_its_env(tmp_path, monkeypatch):
    """A run that raised (a NaN, metrics.csv that could not open) left its wandb run open and,
    where metrics.csv failed, its collector too; the next run of the process logged there."""
    from ace_torchrl.experiments import runner

    run, experiment, closed = _logged(monkeypatch, tmp_path / "done", keep_checkpoints=True)
    run.run()
    assert experiment.exit_codes == [0] and closed == [True]
    # resumed after its end with a summary.json it cannot read: failed, not done
    (run.run_dir / "summary.json").write_text("{not json")
    _logging_to(monkeypatch, experiment)
    resumed = Run.resume(run.run_dir)
    monkeypatch.undo()
    with pytest.raises(ValueError):
        resumed.run()
    assert experiment.exit_codes == [0, 1]

    # a run whose env fails to close at its end: the rest is let go all the same, and the
    # failure raised (the metrics file and the logger's run were left open)
    run, experiment, closed = _logged(monkeypatch, tmp_path / "unclosed")

    def fails(*args, **kwargs):
        raise RuntimeError("the env would not close")

    run.collector.shutdown = fails
    with pytest.raises(RuntimeError, match="would not close"):
        run.run()
    assert experiment.exit_codes == [1] and run.metrics._file.closed
    assert Run.resume(run.run_dir).episodes == 60  # its lock let go too

    run, experiment, closed = _logged(monkeypatch, tmp_path / "nan")
    with torch.no_grad():
        run.agent.critic.rest.weights[0][0, 0, 0] = float("inf")
    with pytest.raises(TrainingError, match=r"became (nan|inf)"):
        run.run()
    assert experiment.exit_codes == [1] and closed == [True]

    run, experiment, closed = _logged(monkeypatch, tmp_path / "csv")

    def damaged(*args, **kwargs):
        raise ValueError("a file damaged past parsing")

    monkeypatch.setattr(runner, "open_metrics", damaged)
    with pytest.raises(TrainingError, match=r"could not open metrics\.csv"):
        run.run()
    assert experiment.exit_codes == [1] and closed == [True]
    monkeypatch.undo()

    import signal

    from ace_torchrl.experiments.runner import Interrupted

    run, experiment, closed = _logged(monkeypatch, tmp_path / "stopped")
    original = run._record_episodes

    def stop(batch):  # what the signal handler does, after the first batch
        run._stop = signal.SIGTERM
        return original(batch)

    run._record_episodes = stop
    with pytest.raises(Interrupted):
        run.run()
    assert experiment.exit_codes == [128 + signal.SIGTERM] and closed == [True]

    def refused(self, ckpt, state):
        raise ConfigError("the checkpoint does not fit")

    _logging_to(monkeypatch, experiment)
    monkeypatch.setattr(Run, "_restore", refused)
    with pytest.raises(ConfigError, match="does not fit"):
        Run.resume(run.run_dir)
    assert experiment.exit_codes == [128 + signal.SIGTERM, 1]  # the resumed run, refused


def test_a_logger_run_ends_once_with_its_exit_code(caplog):
    """wandb's finish gets the exit code; a writer without one (TensorBoard's) is closed, which
    flushes it; a second finish does nothing, and a failing one is a warning."""
    from ace_torchrl.experiments.recording import SafeLogger

    class Holder:
        def __init__(self, experiment):
            self.experiment = experiment

    wandb_run = _RunLog()
    logger = SafeLogger(Holder(wandb_run))
    logger.finish(130)
    logger.finish(0)
    assert wandb_run.exit_codes == [130]

    class Writer:
        closed = 0

        def close(self):
            Writer.closed += 1

    SafeLogger(Holder(Writer())).finish(1)
    assert Writer.closed == 1

    class Broken:
        def finish(self, exit_code=None):
            raise OSError("disk full")

    SafeLogger(Holder(Broken())).finish(1)
    assert "could not finish (disk full)" in caplog.text


def test_a_failed_wandb_run_leaves_the_next_run_of_the_process_its_own(tmp_path, monkeypatch):
    """wandb.init returns the run still open in a script: after a run that diverged, the next
    run of the same process (a loop over seeds) logged into the diverged run."""
    import wandb

    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("HOME", str(tmp_path))
    run = Run(tiny(tmp_path / "a", logger="wandb", method="ma-d"))
    with torch.no_grad():
        run.agent.critic.rest.weights[0][0, 0, 0] = float("inf")
    with pytest.raises(TrainingError):
        run.run()
    assert wandb.run is None  # finished, not left for the next wandb.init to return
    result = Run(tiny(tmp_path / "b", logger="wandb", method="ma-d")).run()
    own = list((result.run_dir / "wandb").glob("offline-run-*"))
    assert own and (result.run_dir / "wandb_run_id").read_text().strip() in own[0].name
