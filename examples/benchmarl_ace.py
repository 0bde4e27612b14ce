"""ACE-D in BenchMARL: ``maddpg_ace`` on the ``ace/ablation`` task, its change fired by the callback.

The same run as ``python -m ace_torchrl.integrations.benchmarl algorithm=maddpg_ace
task=ace/ablation ...``, written out in Python with BenchMARL's own classes. Needs
``pip install "ace-torchrl[benchmarl]"`` (BenchMARL 1.5.2, torchrl 0.11).

    python examples/benchmarl_ace.py --episodes 400 --num-envs 20 --out demo_out/benchmarl
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models import MlpConfig

from ace_torchrl.envs import PRESETS
from ace_torchrl.integrations.benchmarl import AceTagTask, EnvChangeCallback, MaddpgAceConfig


def build(
    *,
    preset: str = "ablation",
    episodes: int = 400,
    num_envs: int = 20,
    out: str | Path = "demo_out/benchmarl",
    method: str = "ace-d",
    seed: int = 0,
) -> tuple[Experiment, EnvChangeCallback]:
    """A BenchMARL experiment of ``episodes`` episodes with the preset's change scaled to it.

    ``method`` is ``"ace-d"`` (ES and AW), ``"es"``, ``"aw"`` or ``"ma-d"`` (BenchMARL's MADDPG).
    """
    task = AceTagTask[preset.upper()].get_task({"episodes": episodes})
    config = ExperimentConfig.get_from_yaml()
    steps = task.max_steps(None)
    config.off_policy_n_envs_per_worker = num_envs
    config.off_policy_collected_frames_per_batch = num_envs * steps  # one episode per world
    config.max_n_frames = episodes * steps
    config.off_policy_train_batch_size = min(256, num_envs * steps)
    config.off_policy_memory_size = max(10_000, 4 * num_envs * steps)
    config.off_policy_n_optimizer_steps = 10
    config.lr = 1e-3
    config.loggers, config.render, config.evaluation, config.create_json = (
        ["csv"],
        False,
        False,
        False,
    )
    config.checkpoint_at_end = True
    Path(out).mkdir(parents=True, exist_ok=True)
    config.save_folder = str(out)
    algorithm = MaddpgAceConfig.get_from_yaml()
    algorithm.screening = method in ("ace-d", "es")
    algorithm.adaptive_weighting = method in ("ace-d", "aw")
    algorithm.aw_m = max(1, num_envs)  # a benchmark refresh every iteration's episodes
    callback = EnvChangeCallback()
    experiment = Experiment(
        task=task,
        algorithm_config=algorithm,
        model_config=MlpConfig.get_from_yaml(),
        seed=seed,
        config=config,
        callbacks=[callback],
    )
    return experiment, callback


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="ablation", choices=sorted(PRESETS))
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--num-envs", type=int, default=20)
    parser.add_argument("--method", default="ace-d", choices=["ace-d", "es", "aw", "ma-d"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="demo_out/benchmarl")
    args = parser.parse_args(argv)
    experiment, callback = build(
        preset=args.preset,
        episodes=args.episodes,
        num_envs=args.num_envs,
        out=args.out,
        method=args.method,
        seed=args.seed,
    )
    start = time.perf_counter()
    experiment.run()
    seconds = time.perf_counter() - start
    summary = {
        "seed": experiment.seed,
        "frames": experiment.total_frames,
        "env_steps_per_s": round(experiment.total_frames / seconds),
        "changes_fired": callback.hook.fired,
        "screening": {
            g: getattr(b, "screening", None) for g, b in experiment.replay_buffers.items()
        },
        "folder": str(experiment.folder_name),
    }
    for key, value in summary.items():
        print(f"{key}: {value}")
    return summary


if __name__ == "__main__":
    main()
