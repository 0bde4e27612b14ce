"""ACE-D in BenchMARL: the ``maddpg_ace`` algorithm, the ``ace/<preset>`` tasks, the change callback.

Importing this module registers them with BenchMARL (:func:`register`). From the command
line (BenchMARL's hydra options, plus ours)::

    python -m ace_torchrl.integrations.benchmarl algorithm=maddpg_ace task=ace/ablation

From Python, as any BenchMARL experiment, with the callback that fires the changes
(``examples/benchmarl_ace.py`` is a complete, tested script)::

    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig
    from ace_torchrl.integrations.benchmarl import AceTagTask, EnvChangeCallback, MaddpgAceConfig

    experiment = Experiment(
        task=AceTagTask.ABLATION.get_task({"episodes": 3000}),
        algorithm_config=MaddpgAceConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        config=ExperimentConfig.get_from_yaml(),  # max_n_frames >= 3000 * 25
        seed=0,
        callbacks=[EnvChangeCallback()],
    )
    experiment.run()

A BenchMARL ``Benchmark`` of several algorithms, tasks and seeds: :class:`AceBenchmark`
(each experiment on an ``ace/`` task gets its own change callback).

Needs ``pip install "ace-torchrl[benchmarl]"`` (BenchMARL 1.5.2 runs on torchrl 0.11).
"""

from __future__ import annotations

try:
    import benchmarl  # noqa: F401
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        'ace_torchrl.integrations.benchmarl needs BenchMARL: pip install "ace-torchrl[benchmarl]"'
    ) from err

from ace_torchrl.integrations.benchmarl.algorithm import MaddpgAce, MaddpgAceConfig
from ace_torchrl.integrations.benchmarl.benchmark import AceBenchmark
from ace_torchrl.integrations.benchmarl.callback import EnvChangeCallback
from ace_torchrl.integrations.benchmarl.registry import ALGORITHM_NAME, CONF_DIR, register
from ace_torchrl.integrations.benchmarl.task import (
    ENV_NAME,
    AceTagClass,
    AceTagTask,
    AceTagTaskConfig,
)

__all__ = [
    "ALGORITHM_NAME",
    "CONF_DIR",
    "ENV_NAME",
    "AceBenchmark",
    "AceTagClass",
    "AceTagTask",
    "AceTagTaskConfig",
    "EnvChangeCallback",
    "MaddpgAce",
    "MaddpgAceConfig",
    "register",
]

register()
