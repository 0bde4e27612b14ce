"""``python -m ace_torchrl.integrations.benchmarl algorithm=maddpg_ace task=ace/ablation [hydra overrides]``.

BenchMARL's ``benchmarl/run.py`` with this package's algorithm and tasks registered, and,
for an ``ace/<preset>`` task, the :class:`EnvChangeCallback` that fires its changes. Any
BenchMARL algorithm for continuous actions runs on the dynamic tasks this way (``algorithm=maddpg`` is the paper's
MA-D), and ``maddpg_ace`` on any BenchMARL task (without changes, ES and AW stay off).

Two of BenchMARL's experiment defaults are adapted to an ``ace/<preset>`` task unless the
command line sets them: with BenchMARL's ``base_experiment`` and neither
``experiment.max_n_frames`` nor ``experiment.max_n_iters`` given, ``max_n_frames`` becomes
the task's schedule (its episodes x ``max_steps``, 750,000 frames for a paper-scale preset,
not BenchMARL's 3,000,000, which would train 2.25M frames past the last change; the
collector rounds it up to whole batches), and a ``wandb`` logger logs offline when there
is no wandb account or no network (``wandb_extra_kwargs.offline``), as ``ace-torchrl train``
does, instead of stopping with wandb's "No API key configured" (a ``WANDB_MODE`` in the
environment, or ``offline``/``mode`` in ``wandb_extra_kwargs``, is left as it is).
"""

from __future__ import annotations

import os
import time
import warnings

import hydra
from benchmarl.hydra_config import load_experiment_from_hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from ace_torchrl.experiments.recording import wandb_online
from ace_torchrl.integrations.benchmarl import ENV_NAME, AceTagTask, EnvChangeCallback
from ace_torchrl.integrations.benchmarl.registry import CONF_DIR


def _ace_defaults(cfg: DictConfig, preset: str, given: set[str], experiment: str) -> list[str]:
    """Fit BenchMARL's experiment defaults to the task (see the module docstring); returns
    what was set, as overrides. Only BenchMARL's own experiment config (``base_experiment``)
    is fitted, and only where the command line sets neither ``max_n_frames`` nor
    ``max_n_iters`` (another length the user chose)."""
    notes = []
    lengths = {"experiment.max_n_frames", "experiment.max_n_iters"}
    if experiment == "base_experiment" and not lengths & given:
        task = AceTagTask[preset.upper()].get_task(OmegaConf.to_container(cfg.task))
        frames = task.schedule().num_episodes * task.options.max_steps
        cfg.experiment.max_n_frames = frames
        notes.append(f"experiment.max_n_frames={frames}")
    extra = cfg.experiment.get("wandb_extra_kwargs") or {}
    # asked already: in the config, or by WANDB_MODE (offline, or disabled: no run at all)
    asked = "offline" in extra or "mode" in extra or bool(os.environ.get("WANDB_MODE"))
    if "wandb" in cfg.experiment.loggers and not asked and not wandb_online():
        cfg.experiment.wandb_extra_kwargs = {**extra, "offline": True}
        notes.append("experiment.wandb_extra_kwargs.offline=true (no wandb account or network)")
    return notes


@hydra.main(version_base=None, config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> None:
    """Build the experiment from the hydra config and run it; print what this process did
    (frames, updates, env steps/s: a restored run's earlier work is not counted)."""
    choices = HydraConfig.get().runtime.choices
    task_name, algorithm_name = choices.task, choices.algorithm
    ace = task_name.split("/")[0] == ENV_NAME
    if ace:
        given = {o.split("=", 1)[0].lstrip("+~") for o in HydraConfig.get().overrides.task}
        preset = task_name.split("/", 1)[1]
        for note in _ace_defaults(cfg, preset, given, choices.experiment):
            print(f"set for the task: {note}")
    print(f"\nAlgorithm: {algorithm_name}, Task: {task_name}")
    print("\nLoaded config:\n")
    print(OmegaConf.to_yaml(cfg))
    callbacks = [EnvChangeCallback()] if ace else []
    with warnings.catch_warnings():
        if ace:  # BenchMARL looks for a TaskConfig only in its own package; the task's options
            # are checked by AceTagClass.options, so "loaded without type checks" is untrue
            warnings.filterwarnings("ignore", message="TaskConfig python dataclass not found")
        experiment = load_experiment_from_hydra(cfg, task_name=task_name, callbacks=callbacks)
    # what a restored experiment (experiment.restore_file=...) had done before this process
    frames_before, iters_before = experiment.total_frames, experiment.n_iters_performed
    start = time.perf_counter()
    experiment.run()
    seconds = time.perf_counter() - start
    fired = callbacks[0].hook.fired if callbacks else []
    config, on_policy = experiment.config, experiment.on_policy
    minibatches = -(-config.train_batch_size(on_policy) // config.train_minibatch_size(on_policy))
    iters = experiment.n_iters_performed - iters_before
    updates = iters * config.n_optimizer_steps(on_policy) * minibatches
    frames = experiment.total_frames - frames_before
    restored = f" (restored at frames={frames_before})" if frames_before else ""
    print(
        f"frames={frames} updates_per_group={updates} seconds={seconds:.1f} "
        f"env_steps_per_s={frames / seconds:.0f} changes_fired={fired}{restored}"
    )


if __name__ == "__main__":
    main()
