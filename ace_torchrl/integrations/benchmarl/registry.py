"""Registration with BenchMARL, the way its own algorithms and tasks are registered.

:func:`register` (run on import of :mod:`ace_torchrl.integrations.benchmarl`) adds
``maddpg_ace`` to ``benchmarl.algorithms.algorithm_config_registry``, each ``ace/<preset>``
task to ``benchmarl.environments.task_config_registry``, and their schemas to hydra's
``ConfigStore`` (``maddpg_ace_config``, ``ace_<preset>_config``), as
``benchmarl/__init__.py`` does for its own. The yaml files are in :data:`CONF_DIR`, which the
command line (``python -m ace_torchrl.integrations.benchmarl``) puts on hydra's search path
beside BenchMARL's own ``conf``.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["ALGORITHM_NAME", "CONF_DIR", "register"]

#: This package's yaml: ``algorithm/maddpg_ace.yaml`` and ``task/ace/<preset>.yaml``.
CONF_DIR = Path(__file__).parent / "conf"
#: The algorithm's name in BenchMARL (``algorithm=maddpg_ace``).
ALGORITHM_NAME = "maddpg_ace"


def register() -> None:
    """Register the algorithm and the tasks with BenchMARL (idempotent).

    Examples:
        >>> from benchmarl.algorithms import algorithm_config_registry
        >>> from benchmarl.environments import task_config_registry
        >>> register()
        >>> algorithm_config_registry["maddpg_ace"].__name__, task_config_registry["ace/ablation"]
        ('MaddpgAceConfig', <AceTagTask.ABLATION: 1>)
    """
    from benchmarl.algorithms import algorithm_config_registry
    from benchmarl.environments import _task_class_registry, task_config_registry

    from ace_torchrl.integrations.benchmarl.algorithm import MaddpgAceConfig
    from ace_torchrl.integrations.benchmarl.task import ENV_NAME, AceTagTask, AceTagTaskConfig

    algorithm_config_registry[ALGORITHM_NAME] = MaddpgAceConfig
    for task in AceTagTask:
        name = f"{ENV_NAME}/{task.name.lower()}"
        task_config_registry[name] = task
        _task_class_registry[name.replace("/", "_")] = AceTagTaskConfig
    try:
        from hydra.core.config_store import ConfigStore
    except ImportError:  # hydra is optional in BenchMARL; the yaml route needs it
        return
    cs = ConfigStore.instance()
    cs.store(name=f"{ALGORITHM_NAME}_config", group="algorithm", node=MaddpgAceConfig)
    for task in AceTagTask:
        cs.store(name=f"{ENV_NAME}_{task.name.lower()}_config", group="task", node=AceTagTaskConfig)
