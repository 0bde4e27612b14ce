"""BenchMARL's :class:`~benchmarl.benchmark.Benchmark` for the dynamic ``ace/`` tasks.

BenchMARL's ``Benchmark`` builds its experiments without callbacks, and a dynamic task
changes only through :class:`~ace_torchrl.integrations.benchmarl.EnvChangeCallback`, so
its experiments would run in phase 0 throughout. :class:`AceBenchmark` is the same
benchmark whose every experiment on an ``ace/`` task gets its own change callback.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence, Set
from typing import Any

from benchmarl.algorithms.common import AlgorithmConfig
from benchmarl.benchmark import Benchmark
from benchmarl.environments import Task, TaskClass
from benchmarl.experiment import Callback, Experiment, ExperimentConfig
from benchmarl.models.common import ModelConfig

from ace_torchrl.experiments.config import EVAL_SEED_OFFSET
from ace_torchrl.integrations.benchmarl.algorithm import MaddpgAceConfig, check_screening
from ace_torchrl.integrations.benchmarl.callback import EnvChangeCallback, check_experiment
from ace_torchrl.integrations.benchmarl.task import AceTagClass, AceTagTask

__all__ = ["AceBenchmark"]


class AceBenchmark(Benchmark):
    """A BenchMARL benchmark whose experiments on ``ace/`` tasks fire their changes.

    Every experiment it yields (:meth:`get_experiments`, so ``run_sequential`` too) is
    BenchMARL's own, built as ``Benchmark`` builds it, with callbacks added: a fresh
    :class:`EnvChangeCallback` where the task is an ``ace/`` task (others get none), then
    one callback from each of ``callbacks``. A callback holds its experiment's state (the
    phase reached, the AW detectors), so none is shared between experiments: ``callbacks``
    are factories, called once per experiment.

    Before any experiment is built, a change of an ``ace/`` task that falls outside an
    algorithm's frames (``experiment_config.max_n_frames``, shared by every experiment and
    not fitted to the task's schedule) is refused, naming the task and the change, as
    :class:`EnvChangeCallback` would refuse it only when that experiment starts. So is a
    ``maddpg_ace`` config whose Experience Screening BenchMARL cannot run (prioritized
    replay, an RNN model, a window no batch fills), which ``MaddpgAce`` would refuse only
    when its experiment is built, after the experiments before it have trained.

    Args:
        algorithm_configs: the algorithms, as BenchMARL's ``Benchmark`` takes them.
        model_config: the policy model's config.
        tasks: the tasks (``Task`` members or built ``TaskClass`` es).
        seeds: the seeds.
        experiment_config: the experiment config, shared by every experiment.
        critic_model_config: the critic model's config (default: ``model_config``).
        callbacks: zero-argument callables, each returning a new BenchMARL ``Callback``.

    Examples:
        >>> from benchmarl.algorithms import MaddpgConfig
        >>> from benchmarl.experiment import ExperimentConfig
        >>> from benchmarl.models import MlpConfig
        >>> from ace_torchrl.integrations.benchmarl import (
        ...     AceBenchmark, AceTagTask, MaddpgAceConfig)
        >>> task = AceTagTask.ABLATION.get_from_yaml()  # 30,000 episodes of 25 steps
        >>> experiment_config = ExperimentConfig.get_from_yaml()
        >>> experiment_config.max_n_frames = 30_000 * 25  # the task's schedule, not the default
        >>> benchmark = AceBenchmark(
        ...     algorithm_configs=[MaddpgConfig.get_from_yaml(), MaddpgAceConfig.get_from_yaml()],
        ...     model_config=MlpConfig.get_from_yaml(),
        ...     tasks=[task],
        ...     seeds={0, 1},
        ...     experiment_config=experiment_config,
        ... )
        Created benchmark with 4 experiments.
        >>> benchmark.run_sequential()  # doctest: +SKIP
    """

    def __init__(
        self,
        algorithm_configs: Sequence[AlgorithmConfig],
        model_config: ModelConfig,
        tasks: Sequence[Task | TaskClass],
        seeds: Set[int],
        experiment_config: ExperimentConfig,
        critic_model_config: ModelConfig | None = None,
        *,
        callbacks: Sequence[Callable[[], Callback]] = (),
    ) -> None:
        callbacks = tuple(callbacks)  # a generator is read once
        for i, factory in enumerate(callbacks):
            if not callable(factory) or isinstance(factory, Callback):
                raise TypeError(
                    f"AceBenchmark: callbacks[{i}] is {factory!r}; give a zero-argument "
                    "callable that returns a new Callback (e.g. the class), one per experiment"
                )
        super().__init__(
            algorithm_configs,
            model_config,
            tasks,
            seeds,
            experiment_config,
            critic_model_config=critic_model_config,
        )
        self.callbacks = callbacks
        critic = critic_model_config if critic_model_config is not None else model_config
        for algorithm_config in self.algorithm_configs:  # not when its experiment is reached
            if isinstance(algorithm_config, MaddpgAceConfig):
                check_screening(
                    algorithm_config,
                    experiment_config,
                    has_rnn=bool(model_config.is_rnn or critic.is_rnn),
                )
        clash = next((s for s in self.seeds if s + EVAL_SEED_OFFSET in self.seeds), None)
        for task in self.tasks:
            built = task.get_task() if isinstance(task, Task) else task
            if not isinstance(built, AceTagClass):
                continue
            if clash is not None and not experiment_config.evaluation_static:
                raise ValueError(
                    f"AceBenchmark: seeds {clash} and {clash + EVAL_SEED_OFFSET} both given: "
                    f"an ace/ task's evaluation env is seeded {EVAL_SEED_OFFSET} above its "
                    "experiment's seed, so one experiment would be evaluated on the other's "
                    "training worlds; leave one of them out"
                )
            for algorithm_config in self.algorithm_configs:
                check_experiment(
                    built.schedule(),
                    built.name,
                    built.max_steps(None),
                    experiment_config,
                    algorithm_config.on_policy(),
                    "AceBenchmark",
                )

    def experiment_callbacks(self, task: Any) -> list[Callback]:
        """The new callbacks of one experiment on ``task``."""
        made = [EnvChangeCallback()] if isinstance(task, (AceTagClass, AceTagTask)) else []
        for factory in self.callbacks:
            callback = factory()
            if not isinstance(callback, Callback):
                raise TypeError(
                    f"AceBenchmark: a callbacks factory returned {callback!r}, not a "
                    "benchmarl.experiment.Callback"
                )
            made.append(callback)
        return made

    def get_experiments(self) -> Iterator[Experiment]:
        """Yields one experiment at a time, in ``Benchmark``'s order, each with its callbacks."""
        for algorithm_config in self.algorithm_configs:
            for task in self.tasks:
                for seed in self.seeds:
                    yield Experiment(
                        task=task,
                        algorithm_config=algorithm_config,
                        seed=seed,
                        model_config=self.model_config,
                        critic_model_config=self.critic_model_config,
                        config=self.experiment_config,
                        callbacks=self.experiment_callbacks(task),
                    )
