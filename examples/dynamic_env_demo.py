"""A dynamic simple_tag environment through one scheduled change, with random actions.

Builds a paper preset (shortened), collects random-action episodes with TorchRL's
``Collector``, switches the phase when the schedule says so (and resets the collector, whose
worlds were already reset in the old phase, so the very next batch plays the new one), then
prints how many episodes and where each group spawned in each phase and saves a PNG of the
phases' regions.

    python examples/dynamic_env_demo.py --preset ablation --backend vmas --episodes 64
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import torch
from torchrl.collectors import Collector

from ace_torchrl.envs import BACKENDS, HUNTER_GROUP, PRESETS, PREY_GROUP, get_preset


def main(argv: list[str] | None = None) -> dict[int, dict[str, list[float]]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="ablation", choices=sorted(PRESETS))
    parser.add_argument("--backend", default="vmas", choices=BACKENDS)
    parser.add_argument("--episodes", type=int, default=64, help="episodes in the whole run")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("demo_out"))
    args = parser.parse_args(argv)

    preset = get_preset(args.preset).with_episodes(args.episodes)
    env = preset.make_env(args.backend, num_envs=args.num_envs, seed=args.seed)
    schedule = preset.schedule
    print(f"preset {preset.name} on {args.backend}: {preset.description}")
    print(f"{schedule.num_episodes} episodes, phase changes at {list(schedule.change_episodes)}")

    # Spawn positions: the self-position slots (2:4) of an episode's first observation, and
    # for obstacles that position plus the relative obstacle slots (4:6, 6:8, ...).
    n_obstacles = env.entity_counts["obstacles"]
    spawns: dict[int, dict[str, list[torch.Tensor]]] = defaultdict(lambda: defaultdict(list))
    started: dict[int, int] = defaultdict(int)  # episodes started in each phase
    collector = Collector(
        env,
        policy=None,  # random actions
        frames_per_batch=args.num_envs * env.max_steps,
        total_frames=-1,
    )
    episodes = 0
    for batch in collector:
        first = batch["step_count"].squeeze(-1) == 0
        phases = batch["phase"].squeeze(-1)[first]
        for p in phases.tolist():
            started[p] += 1
        for group in (HUNTER_GROUP, PREY_GROUP):
            pos = batch[group, "observation"][first][..., 2:4]
            for p in phases.unique().tolist():
                spawns[p][group].append(pos[phases == p].reshape(-1, 2))
        obs = batch[HUNTER_GROUP, "observation"][first][:, 0]  # one hunter per world
        marks = obs[:, 2:4].unsqueeze(1) + obs[:, 4 : 4 + 2 * n_obstacles].reshape(
            -1, n_obstacles, 2
        )
        for p in phases.unique().tolist():
            spawns[p]["obstacles"].append(marks[phases == p].reshape(-1, 2))
        episodes += int(batch["next", "done"].sum())
        target = schedule.phase_at(min(episodes, schedule.num_episodes - 1))
        if target != env.phase:
            # The collector reset the finished worlds before yielding, in the old phase: reset
            # it again so that episode `episodes` on play the new phase (EnvChangeHook does so).
            env.set_phase(target)
            collector.reset()
            print(
                f"after {episodes} episodes: change -> phase {target} (scheduled at episode "
                f"{schedule.change_episodes[target - 1]}), played from episode {episodes} on"
            )
        if episodes >= schedule.num_episodes:
            break
    collector.shutdown()

    summary: dict[int, dict[str, list[float]]] = {}
    for p in sorted(spawns):
        print(f"phase {p} ({preset.phases[p].name}): {started[p]} episodes")
        summary[p] = {}
        for group, chunks in spawns[p].items():
            pos = torch.cat(chunks)
            lo, hi = pos.min(0).values.tolist(), pos.max(0).values.tolist()
            summary[p][group] = [*lo, *hi]
            group = {HUNTER_GROUP: "hunters", PREY_GROUP: "prey"}.get(group, group)
            print(
                f"  {group:9s} {len(pos):5d} spawns  x in [{lo[0]:+.2f}, {hi[0]:+.2f}]"
                f"  y in [{lo[1]:+.2f}, {hi[1]:+.2f}]"
            )
    png = preset.plot(args.out / f"{preset.name}_phases.png")
    print(f"phase regions drawn to {png}")
    return summary


if __name__ == "__main__":
    main()
