"""Where one MADDPG update's time goes: a torch.profiler breakdown of the runner's hot path.

Builds the paper-scale update (500 VMAS worlds, both teams, 2x64 networks, batch 1024), fills
a packed buffer, then profiles ``--updates`` updates exactly as the runner calls them
(``minibatches`` of ``SAMPLE_CHUNK`` per buffer call, then ``MADDPG.update``). Prints the
operators sorted by self CPU time, and the update's phases (sample, forward + losses,
backward, clipping, Adam, soft update) timed with ``record_function`` labels. ``main``
returns the number of updates timed (``--updates``).

    python benchmarks/profile_update.py [--updates 64] [--rows 25] [--compile]
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from ace_torchrl.data import PackTransitions, RowGatherStorage, ScreenedReplayBuffer
from ace_torchrl.envs import make_tag_env
from ace_torchrl.experiments.maddpg import MADDPG
from ace_torchrl.experiments.runner import SAMPLE_CHUNK, minibatches


def build(num_envs: int, batch: int, compile: bool = False) -> tuple[MADDPG, ScreenedReplayBuffer]:
    """A paper-scale agent and a buffer holding ``8 * batch`` or more transitions."""
    torch.manual_seed(0)
    env = make_tag_env("vmas", num_envs=num_envs, seed=0)
    agent = MADDPG(env, compile=compile)
    rb = ScreenedReplayBuffer(
        storage=RowGatherStorage(200_000), min_window=batch, transform=PackTransitions()
    )
    with torch.no_grad():
        data = agent.layout.joint_transitions(env.rollout(25, agent.policy)).reshape(-1)
    while len(rb) < 8 * batch:
        rb.extend(data)
    return agent, rb


def chunks(rb: ScreenedReplayBuffer, updates: int, batch: int):
    """``updates`` minibatches as the runner draws them: ``SAMPLE_CHUNK`` per buffer call,
    the last call the remainder (``--updates`` need not be a multiple of it)."""
    left = updates
    while left > 0:
        k = min(SAMPLE_CHUNK, left)
        yield lambda k=k: list(minibatches(rb, k, batch))
        left -= k


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="profile one MADDPG update")
    parser.add_argument("--num-envs", type=int, default=500)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--updates", type=int, default=64)
    parser.add_argument("--rows", type=int, default=25, help="operators listed")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--compile", action="store_true", help="the compile=True update")
    args = parser.parse_args(argv)
    for flag in ("num_envs", "batch", "updates", "threads"):
        if getattr(args, flag) < 1:
            parser.error(
                f"--{flag.replace('_', '-')} must be at least 1, got {getattr(args, flag)}"
            )
    torch.set_num_threads(args.threads)
    agent, rb = build(args.num_envs, args.batch, args.compile)
    for sample in minibatches(rb, 2 * SAMPLE_CHUNK, args.batch):  # warm-up
        agent.update(sample)
    done = 0  # the updates run, which every per-update figure divides by
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for draw in chunks(rb, args.updates, args.batch):
            with record_function("sample"):
                samples = draw()
            for sample in samples:
                with record_function("update"):
                    agent.update(sample)
                done += 1
    wall = (time.perf_counter() - start) / done * 1e3
    print(f"{done} updates profiled: {wall:.2f} ms per update (profiler on)")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.rows))
    # the same updates without the profiler, timed as a whole
    done = 0
    start = time.perf_counter()
    for draw in chunks(rb, args.updates, args.batch):
        for sample in draw():
            agent.update(sample)
            done += 1
    print(f"without profiler: {(time.perf_counter() - start) / done * 1e3:.2f} ms/update")
    return done


if __name__ == "__main__":
    main()
