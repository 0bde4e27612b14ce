"""ACE-D in BenchMARL (ace_torchrl.integrations.benchmarl): registration, one change, checkpoints.

BenchMARL 1.5.2 needs torchrl < 0.12, so these run in the low-end venv (`make test-low`).
"""

from __future__ import annotations

import math
import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("benchmarl", reason="BenchMARL is installed in the low-end venv only")

import torch
from benchmarl.algorithms import algorithm_config_registry
from benchmarl.environments import task_config_registry
from benchmarl.experiment import Callback, Experiment

from ace_torchrl.envs import PRESETS
from ace_torchrl.integrations.benchmarl import (
    CONF_DIR,
    AceTagTask,
    EnvChangeCallback,
    MaddpgAceConfig,
)
from ace_torchrl.integrations.benchmarl.algorithm import group_seed

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "benchmarl_ace.py"
NUM_ENVS, EPISODES = 4, 24  # 6 iterations of one episode per world; the change at episode 8


class Phases(Callback):
    """Per iteration: the phases the batch was played in (any algorithm)."""

    def __init__(self) -> None:
        super().__init__()
        self.phases: list[list[int]] = []

    def on_batch_collected(self, batch):
        self.phases.append(sorted(batch["phase"].unique().tolist()))


class Record(Phases):
    """Per iteration: the phases the batch was played in, and AW's switch during training."""

    def __init__(self) -> None:
        super().__init__()
        self.aw_active: dict[str, list[float]] = {}

    def on_train_end(self, training_td, group):
        self.aw_active.setdefault(group, []).append(float(training_td["aw_active"].mean()))


def _example():
    return runpy.run_path(str(EXAMPLE), run_name="example")


def _tiny(tmp_path, **kwargs):
    experiment, callback = _example()["build"](
        episodes=EPISODES, num_envs=NUM_ENVS, out=tmp_path, **kwargs
    )
    experiment.config.off_policy_n_optimizer_steps = 2
    return experiment, callback


def _rebuilt(experiment, *, task=None, algorithm=None, callbacks=None):
    """A new experiment from ``experiment``'s task, models and config (``task`` and
    ``algorithm`` in their place, if given): what it refuses or warns about is the check's."""
    return Experiment(
        task=task or experiment.task,
        algorithm_config=algorithm or experiment.algorithm_config,
        model_config=experiment.model_config,
        seed=0,
        config=experiment.config,
        callbacks=callbacks,
    )


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One tiny ACE-D experiment, run to the end (a checkpoint is written at the end)."""
    experiment, callback = _tiny(tmp_path_factory.mktemp("bm"))
    record = Record()
    record.experiment = experiment
    experiment.callbacks.append(record)
    experiment.run()
    return experiment, callback, record


class TestRegistration:
    def test_algorithm_and_every_preset_are_registered(self):
        assert algorithm_config_registry["maddpg_ace"] is MaddpgAceConfig
        assert {t.name.lower() for t in AceTagTask} == set(PRESETS)
        for name in PRESETS:
            assert task_config_registry[f"ace/{name}"] is AceTagTask[name.upper()]
            assert (CONF_DIR / "task" / "ace" / f"{name}.yaml").is_file()
            AceTagTask[name.upper()].get_from_yaml()  # the yaml is a valid config

    def test_yaml_defaults_are_the_dataclass_defaults(self):
        assert MaddpgAceConfig.get_from_yaml() == MaddpgAceConfig()

    def test_unknown_task_option_is_named(self):
        with pytest.raises(ValueError, match=r"ace/ablation: unknown task option 'episode'"):
            AceTagTask.ABLATION.get_task({"episode": 10})

    def test_bad_task_value_is_named(self):
        with pytest.raises(ValueError, match=r"backend must be one of"):
            AceTagTask.ABLATION.get_task({"backend": "gym"})
        for field in ("episodes", "max_steps"):  # ChangeSchedule's or the env's error, after
            with pytest.raises(ValueError, match=rf"ace/ablation: {field} must be an int >= 1"):
                AceTagTask.ABLATION.get_task({field: 0})
        # refused only when the env was built, inside Experiment(...), without the task's name
        with pytest.raises(ValueError, match="ace/ablation: mpe_faithful must be a bool"):
            AceTagTask.ABLATION.get_task({"mpe_faithful": "false"})
        with pytest.raises(ValueError, match="ace/ablation: mpe_faithful=false is a VMAS option"):
            AceTagTask.ABLATION.get_task({"backend": "mpe", "mpe_faithful": False})
        AceTagTask.ABLATION.get_task({"backend": "mpe", "mpe_faithful": True})  # mpe2's own

    def test_a_switch_that_is_not_a_bool_is_named(self):
        """From Python a string slips past the dataclass: "false" is truthy, so it was on."""
        base = MaddpgAceConfig.get_from_yaml().__dict__
        for name in ("screening", "adaptive_weighting"):
            with pytest.raises(ValueError, match=rf"maddpg_ace: {name} must be true or false"):
                MaddpgAceConfig(**{**base, name: "false"})

    def test_task_options_are_read_when_used(self):
        """BenchMARL's tasks read their ``config`` when they build an env, and its docs change
        options with ``task.config.update(...)``: an update takes effect, a typo is refused."""
        task = AceTagTask.ABLATION.get_task()
        task.config.update({"episodes": 300, "max_steps": 50})
        assert task.schedule().change_episodes == (100,)
        assert task.max_steps(None) == 50
        env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
        assert env.max_steps == 50
        task.config["episode"] = 10
        with pytest.raises(ValueError, match="unknown task option 'episode'"):
            task.schedule()

    def test_an_option_set_after_the_config_was_built_is_checked(self, tmp_path):
        """``MaddpgAceConfig`` checks its values when built; one set afterwards (as the
        example sets its options) is checked when the algorithm is built from it."""
        example = _example()
        algorithm = MaddpgAceConfig.get_from_yaml()
        algorithm.aw_stop = "Steady"
        experiment, _ = example["build"](episodes=EPISODES, num_envs=NUM_ENVS, out=tmp_path)
        with pytest.raises(ValueError, match="aw_stop must be one of"):
            _rebuilt(experiment, algorithm=algorithm, callbacks=[EnvChangeCallback()])

    def test_a_dynamic_task_without_the_change_callback_warns(self, tmp_path):
        experiment, _ = _tiny(tmp_path)
        with pytest.warns(UserWarning, match="changes only through EnvChangeCallback"):
            _rebuilt(experiment)

    def test_unknown_algorithm_option_is_named(self):
        with pytest.raises(TypeError, match="aw_mod"):
            MaddpgAceConfig(aw_mod="robust")
        with pytest.raises(ValueError, match=r"aw_mode must be one of"):
            MaddpgAceConfig(aw_mode="bold")


class TestRefusedBeforeTraining:
    def test_a_change_outside_the_frames_names_it(self, tmp_path):
        task = AceTagTask.ABLATION.get_task({})  # the preset's 30,000 episodes, change at 10,000
        experiment, _ = _tiny(tmp_path)
        with pytest.raises(ValueError, match=r"change 1 of task ablation is at episode 10000"):
            _rebuilt(experiment, task=task, callbacks=[EnvChangeCallback()])

    def test_a_change_that_would_fire_after_the_last_batch_is_refused(self, tmp_path):
        """A change fires after the iteration whose batch finishes its episode: at episode 9
        with 4 episodes a batch that is after batch 3 (episode 12), the last of 300 frames.
        The check passed (9 * 25 < 300), the change was reported fired and never played."""
        experiment, _ = _tiny(tmp_path)
        task = AceTagTask.ABLATION.get_task({"episodes": 27})  # the change at episode 9
        experiment.config.max_n_frames = 300
        with pytest.raises(
            ValueError,
            match=r"change 1 of task ablation \(episode 9\) fires after iteration 3, the last "
            r"of the experiment's 3 iteration\(s\) of 100 frames",
        ):
            _rebuilt(experiment, task=task, callbacks=[EnvChangeCallback()])

    def test_two_changes_that_would_fire_after_one_batch_are_refused(self, tmp_path):
        """continuous_1's changes at episodes 2 and 7 of 12, 8 episodes a batch: both fired
        after batch 1 and phase 1 was never played, without a word."""
        experiment, _ = _tiny(tmp_path)
        task = AceTagTask.CONTINUOUS_1.get_task({"episodes": 12})
        experiment.config.off_policy_collected_frames_per_batch = NUM_ENVS * 50
        experiment.config.max_n_frames = 12 * 25
        with pytest.raises(
            ValueError,
            match=r"changes 1 and 2 of task continuous_1 \(episodes 2 and 7\) both fire after "
            r"iteration 1, so no batch would be played in change 1's phase \(200 frames",
        ):
            _rebuilt(experiment, task=task, callbacks=[EnvChangeCallback()])
        experiment.config.off_policy_collected_frames_per_batch = NUM_ENVS * 25  # 4 a batch
        _rebuilt(experiment, task=task, callbacks=[EnvChangeCallback()])  # fire after 1 and 2

    def test_a_batch_that_ends_mid_episode_plays_the_change(self, tmp_path):
        """VMAS's ``done()`` is one element expanded over the worlds; carried into the next
        batch (30 steps a world a batch, 25 an episode), the collector's reset at the change
        could not write into it ("more than one element ... refers to a single memory
        location")."""
        experiment, _ = _tiny(tmp_path)
        experiment.config.off_policy_collected_frames_per_batch = NUM_ENVS * 30
        experiment.config.max_n_frames = 5 * NUM_ENVS * 30
        callback, record = EnvChangeCallback(), Record()
        rebuilt = _rebuilt(experiment, callbacks=[callback, record])
        record.experiment = rebuilt
        rebuilt.run()
        assert callback.hook.fired == [(1, 8)]  # batch 2 ends 2 episodes and 10 steps a world
        assert record.phases == [[0], [0], [1], [1], [1]]

    def test_a_window_smaller_than_a_batch_names_the_fields(self, tmp_path):
        experiment, _ = _tiny(tmp_path)
        algorithm = MaddpgAceConfig(min_window=10_000)
        with pytest.raises(
            ValueError, match=r"off_policy_collected_frames_per_batch=100.*min_window=10000"
        ):
            _rebuilt(experiment, algorithm=algorithm, callbacks=[EnvChangeCallback()])


class TestEvaluationSeed:
    def test_the_evaluation_env_does_not_replay_the_training_starts(self, tmp_path):
        """BenchMARL seeds both envs with the experiment's seed; an ace env draws its starts
        from its own generator, so evaluation replayed the training resets' starts."""
        experiment, _ = _tiny(tmp_path)
        twin = experiment.task.get_env_fun(
            experiment.config.evaluation_episodes, True, experiment.seed, "cpu"
        )()  # what the evaluation env was before the callback reseeded it
        key = ("adversary", "observation")
        assert not torch.equal(experiment.test_env.reset()[key], twin.reset()[key])
        experiment.config.evaluation_static = True  # BenchMARL's own seeding, left as it is
        static = _rebuilt(experiment, callbacks=[EnvChangeCallback()])
        twin = experiment.task.get_env_fun(
            experiment.config.evaluation_episodes, True, static.seed, "cpu"
        )()
        assert torch.equal(static.test_env.reset()[key], twin.reset()[key])


class TestOneChange:
    def test_fires_once_after_the_iteration_that_reaches_it(self, finished):
        _, callback, record = finished
        assert callback.hook.fired == [(1, 8)]  # 4 episodes an iteration; change at 8
        # The change fires after iteration 2's training and the collector is reset, so
        # iteration 3's batch is played entirely in the new phase.
        assert record.phases == [[0], [0], [1], [1], [1], [1]]

    def test_es_window_holds_only_post_change_data(self, finished):
        experiment, _, _ = finished
        for group, buffer in experiment.replay_buffers.items():
            assert buffer.screening, group
            assert len(buffer) == 6 * NUM_ENVS * 25
            assert buffer.window_size == 4 * NUM_ENVS * 25  # the 4 post-change batches
            phases = torch.cat([buffer.sample()["phase"] for _ in range(20)])
            assert (phases == 1).all(), group

    def test_aw_switches_on_at_the_change(self, finished):
        experiment, _, record = finished
        for group, active in record.aw_active.items():
            assert active == [0.0, 0.0, 1.0, 1.0, 1.0, 1.0], group
            assert experiment.losses[group].active
            assert experiment.losses[group].benchmark.num_changes == 1

    def test_each_group_redraws_from_its_own_stream(self, finished):
        experiment, _, _ = finished
        seeds = [experiment.losses[g]._generator.initial_seed() for g in experiment.group_map]
        assert len(seeds) == 2 and seeds[0] != seeds[1]  # not the same draws for both teams
        assert seeds == [group_seed(experiment.seed, k) for k in range(2)]

    def test_example_summary(self, tmp_path, capsys):
        summary = _example()["main"](
            [
                *("--episodes", "16", "--num-envs", "4", "--method", "ma-d", "--seed", "3"),
                "--out",
                str(tmp_path),
            ]
        )
        assert summary["seed"] == 3
        assert summary["changes_fired"] == [(1, 8)]
        assert summary["screening"] == {"adversary": None, "agent": None}  # plain MADDPG
        assert summary["env_steps_per_s"] > 0
        assert "env_steps_per_s" in capsys.readouterr().out


class TestAwStop:
    def test_each_aw_group_has_a_detector_fed_since_the_change(self, finished):
        experiment, callback, _ = finished
        assert experiment.algorithm.aw_stop == "steady"
        assert set(callback.aw_detectors) == set(experiment.group_map)
        for group, detector in callback.aw_detectors.items():
            assert detector.since == 8  # reset at the change
            assert detector._ep == [12.0, 16.0, 20.0, 24.0], group  # the 4 post-change batches
            assert all(math.isfinite(y) for y in detector._y)
            assert not detector.converged  # 16 episodes: far from its 5,000-episode hold

    def test_a_settled_curve_switches_its_groups_aw_off(self, tmp_path):
        experiment, callback = _tiny(tmp_path)
        experiment.config.max_n_frames = 12 * 25  # to the change (episode 8) and one more
        experiment.run()
        (group, other) = sorted(experiment.group_map)
        assert experiment.losses[group].active and experiment.losses[other].active
        callback.aw_detectors[group].converged = True  # as OnlineSteadyState reports it
        batch = experiment.replay_buffers[group].sample()
        assert experiment.losses[group](batch)["aw_active"].item() == 0.0
        assert not experiment.losses[group].active and experiment.losses[other].active
        state = {}
        callback.on_state_dict(state)
        assert state["ace_aw_detectors"][group]["converged"]
        experiment.close()

    def test_never_keeps_aw_to_the_next_change(self, tmp_path):
        built, _ = _tiny(tmp_path)
        algorithm = MaddpgAceConfig(**{**vars(built.algorithm_config), "aw_stop": "never"})
        callback = EnvChangeCallback()
        experiment = Experiment(
            task=built.task,
            algorithm_config=algorithm,
            model_config=built.model_config,
            seed=0,
            config=built.config,
            callbacks=[callback],
        )
        assert callback.aw_detectors == {}
        assert all(loss.stop_criterion is None for loss in experiment.losses.values())
        for e in (built, experiment):
            e.close()

    def test_a_bad_value_is_named(self):
        with pytest.raises(ValueError, match="aw_stop must be one of"):
            MaddpgAceConfig(aw_stop="soon")

    def test_collect_with_grad_is_refused(self, tmp_path):
        experiment, _ = _tiny(tmp_path)
        experiment.config.collect_with_grad = True
        with pytest.raises(ValueError, match="collect_with_grad=true"):
            _rebuilt(experiment, callbacks=[EnvChangeCallback()])


class TestCheckpoint:
    def test_round_trip_restores_es_aw_and_the_phase(self, finished):
        experiment, callback, _ = finished
        checkpoint = sorted(Path(experiment.folder_name).glob("checkpoints/*.pt"))[-1]
        restored = Experiment.reload_from_file(str(checkpoint))
        (again,) = [c for c in restored.callbacks if isinstance(c, EnvChangeCallback)]
        assert again.hook.fired == callback.hook.fired
        for group in experiment.group_map:
            before, after = experiment.replay_buffers[group], restored.replay_buffers[group]
            assert (after.screening, after.window_size, len(after)) == (
                before.screening,
                before.window_size,
                len(before),
            )
            assert (after.sample()["phase"] == 1).all()
            a, b = experiment.losses[group], restored.losses[group]
            assert b.active and b.benchmark.state_dict().keys() == a.benchmark.state_dict().keys()
            assert b.benchmark.episodes_since_change == a.benchmark.episodes_since_change
            for k, v in a.state_dict().items():
                if isinstance(v, torch.Tensor):
                    assert torch.equal(v, b.state_dict()[k]), k
            assert (
                again.aw_detectors[group].state_dict() == callback.aw_detectors[group].state_dict()
            )
        assert (restored.collector.env.rollout(2)["phase"] == 1).all()  # the env's phase too
        restored.close()

    def test_a_state_from_before_the_change_puts_both_envs_back(self, tmp_path):
        """The callback's two envs did not say their phase, so the hook, loading a state from
        before the first change, left both in phase 1 while it counted phase 0: the change
        would fire a second time."""
        from ace_torchrl.integrations.benchmarl.callback import _Envs
        from ace_torchrl.trainers import EnvChangeHook

        experiment, _ = _tiny(tmp_path)
        envs = _Envs(experiment.collector.env, experiment.test_env)
        hook = EnvChangeHook(experiment.task.schedule(), envs)
        before = hook.state_dict()
        hook.step(EPISODES // 2)  # past the change at episode 8
        assert envs.phase == 1 and hook.fired
        hook.load_state_dict(before)
        assert envs.phase == 0 and [e.phase for e in envs.envs] == [0, 0]
        envs.envs[1].set_phase(1)  # the two disagree: the hook puts them back in step
        assert envs.phase == -1
        hook.load_state_dict(before)
        assert [e.phase for e in envs.envs] == [0, 0]
        experiment.close()

    def test_a_task_whose_envs_cannot_change_phase_is_refused_by_name(self, tmp_path):
        from types import SimpleNamespace

        from ace_torchrl.envs import ChangeSchedule

        experiment, _ = _tiny(tmp_path)
        plain = SimpleNamespace(  # a task given a schedule= whose envs have no phases
            task=SimpleNamespace(name="VMAS_NAVIGATION"),
            collector=SimpleNamespace(env=object()),
            test_env=object(),
            max_steps=experiment.max_steps,
            config=experiment.config,
            on_policy=False,
        )
        callback = EnvChangeCallback(schedule=ChangeSchedule(24, (8,)))
        callback.experiment = plain  # an AttributeError ('phases') before
        with pytest.raises(TypeError, match="VMAS_NAVIGATION's envs cannot change phase"):
            callback.on_setup()
        experiment.close()


class TestCommandLine:
    TINY = (
        "algorithm=maddpg_ace",
        "task=ace/ablation",
        f"task.episodes={EPISODES}",
        f"experiment.max_n_frames={EPISODES * 25}",
        f"experiment.off_policy_n_envs_per_worker={NUM_ENVS}",
        f"experiment.off_policy_collected_frames_per_batch={NUM_ENVS * 25}",
        "experiment.off_policy_train_batch_size=64",
        "experiment.off_policy_n_optimizer_steps=1",
        "experiment.off_policy_memory_size=2000",
        "experiment.loggers=[]",
        "experiment.evaluation=false",
        "experiment.render=false",
        "experiment.create_json=false",
    )

    def _run(self, args, cwd, env=None):
        cmd = [sys.executable, "-m", "ace_torchrl.integrations.benchmarl", *args]
        return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600, env=env)

    def test_benchmarls_defaults_are_fitted_to_the_task(self, tmp_path):
        """Without experiment.max_n_frames and with BenchMARL's default loggers (csv, wandb)
        on a machine with no wandb account: the run stops at the task's last episode, and
        wandb logs offline instead of stopping with "No API key configured"."""
        args = [
            a
            for a in self.TINY
            if not a.startswith(("experiment.max_n_frames", "experiment.loggers"))
        ]
        env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
        env["HOME"] = str(tmp_path)  # no ~/.netrc: no wandb login
        out = self._run(args, tmp_path, env=env)
        assert out.returncode == 0, out.stderr[-2000:]
        assert f"set for the task: experiment.max_n_frames={EPISODES * 25}" in out.stdout
        assert "experiment.wandb_extra_kwargs.offline=true" in out.stdout
        assert f"frames={EPISODES * 25} " in out.stdout
        assert list(tmp_path.rglob("offline-run-*"))  # wandb's offline run, to `wandb sync`
        # what the command line sets is left alone
        out = self._run([*args, "experiment.max_n_frames=300", "experiment.loggers=[]"], tmp_path)
        assert out.returncode == 0, out.stderr[-2000:]
        assert "set for the task" not in out.stdout
        assert "frames=300 " in out.stdout
        # so are another length (max_n_iters) and a WANDB_MODE of the user's
        out = self._run(
            [*args, "experiment.max_n_iters=3"], tmp_path, {**env, "WANDB_MODE": "disabled"}
        )
        assert out.returncode == 0, out.stderr[-2000:]
        assert "set for the task" not in out.stdout
        assert f"frames={3 * NUM_ENVS * 25} " in out.stdout

    def test_one_command_runs_with_the_change(self, tmp_path):
        out = self._run(self.TINY, tmp_path)
        assert out.returncode == 0, out.stderr[-2000:]
        assert "changes_fired=[(1, 8)]" in out.stdout
        assert "env_steps_per_s=" in out.stdout
        # the task's options are checked by AceTagClass: BenchMARL's "without type checks"
        # warning (it looks for a TaskConfig in its own package only) is not printed
        assert "TaskConfig python dataclass not found" not in out.stderr

    def test_only_benchmarls_own_experiment_config_is_fitted(self, monkeypatch):
        """`experiment=mine` brings its own max_n_frames: it is the user's, not replaced."""
        from omegaconf import OmegaConf

        from ace_torchrl.integrations.benchmarl.__main__ import _ace_defaults

        monkeypatch.setenv("WANDB_MODE", "offline")
        task = {"backend": "vmas", "episodes": None, "max_steps": 25, "reward": None}
        cfg = OmegaConf.create(
            {"task": task, "experiment": {"max_n_frames": 1000, "loggers": ["csv"]}}
        )
        assert _ace_defaults(cfg, "ablation", set(), "mine") == []
        assert cfg.experiment.max_n_frames == 1000
        assert _ace_defaults(cfg, "ablation", set(), "base_experiment") == [
            "experiment.max_n_frames=750000"
        ]

    def test_a_restored_run_reports_only_what_it_did(self, tmp_path):
        args = [
            *self.TINY,
            f"experiment.save_folder={tmp_path}",
            "experiment.checkpoint_at_end=true",
        ]
        first = self._run(args, tmp_path)
        assert first.returncode == 0, first.stderr[-2000:]
        assert f"frames={EPISODES * 25} " in first.stdout
        (checkpoint,) = tmp_path.rglob("checkpoint_*.pt")
        again = self._run([*args, f"experiment.restore_file={checkpoint}"], tmp_path)
        assert again.returncode == 0, again.stderr[-2000:]
        # restored at the end: this process collected nothing (it said frames=600 before)
        assert "frames=0 updates_per_group=0" in again.stdout
        assert f"(restored at frames={EPISODES * 25})" in again.stdout

    def test_an_unknown_option_is_named(self, tmp_path):
        out = self._run([*self.TINY, "+algorithm.aw_mod=robust"], tmp_path)
        assert out.returncode != 0 and "aw_mod" in out.stderr


class TestBenchmark:
    """AceBenchmark: BenchMARL's Benchmark, each ace/ experiment with its own change callback."""

    @staticmethod
    def _benchmark(tmp_path, more_tasks=(), **kwargs):
        from benchmarl.algorithms import MaddpgConfig
        from benchmarl.models import MlpConfig

        from ace_torchrl.integrations.benchmarl import AceBenchmark

        experiment, _ = _tiny(tmp_path)  # its task and config: 24 episodes, the change at 8
        return AceBenchmark(
            algorithm_configs=[MaddpgConfig.get_from_yaml(), MaddpgAceConfig.get_from_yaml()],
            model_config=MlpConfig.get_from_yaml(),
            tasks=[experiment.task, *more_tasks],
            seeds=kwargs.pop("seeds", {0}),
            experiment_config=experiment.config,
            **kwargs,
        )

    def test_each_experiment_fires_the_change_with_its_own_callbacks(self, tmp_path):
        benchmark = self._benchmark(tmp_path, callbacks=[Phases])
        experiments = list(benchmark.get_experiments())
        assert [e.algorithm_config.associated_class().__name__ for e in experiments] == [
            "Maddpg",
            "MaddpgAce",
        ]
        for experiment in experiments:
            assert [type(c) for c in experiment.callbacks] == [EnvChangeCallback, Phases]
        assert experiments[0].callbacks[0] is not experiments[1].callbacks[0]
        assert experiments[0].callbacks[1] is not experiments[1].callbacks[1]
        for experiment in experiments:  # BenchMARL's MADDPG too: the task changes for both
            experiment.run()
            change, record = experiment.callbacks
            assert change.hook.fired == [(1, 8)]
            assert record.phases == [[0], [0], [1], [1], [1], [1]]
        buffer = experiments[1].replay_buffers["adversary"]
        assert buffer.screening and (buffer.sample()["phase"] == 1).all()

    def test_run_sequential_runs_what_get_experiments_builds(self, tmp_path, monkeypatch):
        ran = []
        monkeypatch.setattr(Experiment, "run", lambda self: ran.append(self.callbacks))
        self._benchmark(tmp_path).run_sequential()
        assert [[type(c) for c in callbacks] for callbacks in ran] == [[EnvChangeCallback]] * 2

    def test_a_static_task_gets_no_change_callback(self, tmp_path):
        from benchmarl.environments import VmasTask

        benchmark = self._benchmark(tmp_path, callbacks=[Phases])
        made = benchmark.experiment_callbacks(VmasTask.BALANCE.get_from_yaml())
        assert [type(c) for c in made] == [Phases]
        made = benchmark.experiment_callbacks(AceTagTask.ABLATION)  # the enum, as Benchmark takes
        assert [type(c) for c in made] == [EnvChangeCallback, Phases]

    def test_a_callback_instead_of_a_factory_is_refused(self, tmp_path):
        with pytest.raises(TypeError, match=r"callbacks\[0\] is .*Phases.*one per experiment"):
            self._benchmark(tmp_path, callbacks=[Phases()])
        benchmark = self._benchmark(tmp_path, callbacks=[lambda: "not a callback"])
        with pytest.raises(TypeError, match="returned 'not a callback', not a benchmarl"):
            benchmark.experiment_callbacks(AceTagTask.ABLATION)

    def test_callback_factories_may_come_from_a_generator(self, tmp_path):
        benchmark = self._benchmark(tmp_path, callbacks=(f for f in [Phases]))
        made = benchmark.experiment_callbacks(AceTagTask.ABLATION)
        assert [type(c) for c in made] == [EnvChangeCallback, Phases]

    def test_a_change_outside_the_frames_is_refused_before_any_experiment(self, tmp_path):
        # the 24-episode experiment config cannot hold the full ablation's change at 10,000:
        # refused at construction, not after the first task's experiments have trained
        with pytest.raises(
            ValueError,
            match=r"AceBenchmark: change 1 of task ablation is at "
            r"episode 10000 .*raise experiment.max_n_frames",
        ):
            self._benchmark(tmp_path, more_tasks=[AceTagTask.ABLATION])

    def test_an_es_window_no_batch_fills_is_refused_before_any_experiment(self, tmp_path):
        """MaddpgAce refused it only when its experiment was built: after the experiments
        before it (BenchMARL's MADDPG here) had trained."""
        from benchmarl.algorithms import MaddpgConfig
        from benchmarl.models import MlpConfig

        from ace_torchrl.integrations.benchmarl import AceBenchmark

        experiment, _ = _tiny(tmp_path)
        frames = experiment.config.collected_frames_per_batch(False)
        wide = MaddpgAceConfig.get_from_yaml()
        wide.min_window = frames + 1
        built = []

        def benchmark(ace):
            return AceBenchmark(
                algorithm_configs=[MaddpgConfig.get_from_yaml(), ace],
                model_config=MlpConfig.get_from_yaml(),
                tasks=[experiment.task],
                seeds={0},
                experiment_config=experiment.config,
                callbacks=[lambda: built.append(1) or Phases()],
            )

        with pytest.raises(ValueError, match=rf"fewer than min_window={frames + 1}"):
            benchmark(wide)
        experiment.config.off_policy_use_prioritized_replay_buffer = True
        with pytest.raises(ValueError, match="cannot be combined"):
            benchmark(MaddpgAceConfig.get_from_yaml())
        assert built == []

    def test_seeds_10000_apart_are_refused(self, tmp_path):
        """An ace/ task's evaluation env is seeded 10000 above the experiment's seed."""
        with pytest.raises(ValueError, match=r"AceBenchmark: seeds 3 and 10003 both given"):
            self._benchmark(tmp_path, seeds={3, 10003})
