"""``python -m ace_torchrl.integrations.benchmarl algorithm=maddpg_ace task=ace/ablation [hydra overrides]``.

BenchMARL's ``benchmarl/run.py`` with this package's algorithm and tasks registered, and,
for an ``ace/<preset>`` task, the :class:`EnvChangeCallback` that fires its changes. Any
BenchMARL algorithm runs on the dynamic tasks this way (``algorithm=maddpg`` is the paper's
MA-D), and ``maddpg_ace`` on any BenchMARL task (without changes, ES and AW stay off).

Two of BenchMARL's experiment defaults are adapted to an ``ace/<preset>`` task unless the
command line sets them: ``experiment.max_n_frames`` becomes the task's schedule (its episodes
x ``max_steps``, 750,000 frames for a paper-scale preset, not BenchMARL's 3,000,000, which
would train 2.25M frames past the last change), and a ``wandb`` logger logs offline when there
is no wandb account or no network (``wandb_extra_kwargs.offline``), as ``ace-torchrl train``
does, instead of stopping with wandb's "No API key configured".
"""

from __future__ import annotations

import time

import hydra
from benchmarl.hydra_config import load_experiment_from_hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from ace_torchrl.experiments.recording import wandb_online
from ace_torchrl.integrations.benchmarl import ENV_NAME, AceTagTask, EnvChangeCallback
from ace_torchrl.integrations.benchmarl.registry import CONF_DIR


def _ace_defaults(cfg: DictConfig, preset: str, given: set[str]) -> list[str]:
    """Fit BenchMARL's experiment defaults to the task (see the module docstring); returns
    what was set, as overrides."""
    notes = []
    if "experiment.max_n_frames" not in given:
        task = AceTagTask[preset.upper()].get_task(OmegaConf.to_container(cfg.task))
        frames = task.schedule().num_episodes * task.options.max_steps
        cfg.experiment.max_n_frames = frames
        notes.append(f"experiment.max_n_frames={frames}")
    extra = cfg.experiment.get("wandb_extra_kwargs") or {}
    asked = "offline" in extra or "mode" in extra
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
        for note in _ace_defaults(cfg, task_name.split("/", 1)[1], given):
            print(f"set for the task: {note}")
    print(f"\nAlgorithm: {algorithm_name}, Task: {task_name}")
    print("\nLoaded config:\n")
    print(OmegaConf.to_yaml(cfg))
    callbacks = [EnvChangeCallback()] if ace else []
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
