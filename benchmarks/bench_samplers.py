"""Cost of a sample: ChangePointSampler against TorchRL's RandomSampler and PrioritizedSampler.

Two levels, both at capacity 1e6 and batch 1024 by default:

* sampler: ``sampler.sample(storage, batch)`` alone (index generation only);
* buffer: ``rb.sample()`` of a full MADDPG-sized multi-agent transition (the keys and shapes
  ``make_tag_env`` produces for 3 hunters and 3 prey), index generation plus the gather.

ChangePointSampler is timed in each state it can be in: not screening; screening over one run
of slots (the circular writer, no wrap yet); over a run that wraps around the storage's end;
over scattered slots (a writer that picks its own). Contenders alternate over several rounds
and each reports its median, so machine noise hits all alike.

TorchRL's ``PrioritizedSampler`` (alpha 0.6, beta 0.4, every slot holding a priority) is
timed at the sampler level the way a prioritized run uses it: ``sample`` plus
``update_priority`` of the sampled slots. ``prioritized_over_change_point`` is its cost over
ChangePointSampler's most expensive state (the target is >= 3: screening costs a fraction
of what prioritisation costs).

    python benchmarks/bench_samplers.py --json      # last line: one JSON object
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyTensorStorage,
    PrioritizedSampler,
    RandomSampler,
    TensorDictReplayBuffer,
)

from ace_torchrl.data import ChangePointSampler, ScreenedReplayBuffer


def transitions(n: int) -> TensorDict:
    """``n`` zero transitions with the layout of ``make_tag_env`` (3 hunters, 3 prey)."""

    def group(k: int, obs: int, act: int, with_reward: bool) -> TensorDict:
        fields = {
            "observation": torch.zeros(n, k, obs),
            "done": torch.zeros(n, k, 1, dtype=torch.bool),
            "terminated": torch.zeros(n, k, 1, dtype=torch.bool),
            "episode_reward": torch.zeros(n, k, 1),
        }
        if with_reward:
            fields["reward"] = torch.zeros(n, k, 1)
        else:
            fields["action"] = torch.zeros(n, k, act)
        return TensorDict(fields, [n, k])

    def root(with_reward: bool) -> dict:
        flags = {
            k: torch.zeros(n, 1, dtype=torch.bool) for k in ("done", "terminated", "truncated")
        }
        return {
            "adversary": group(3, 24, 2, with_reward),
            "agent": group(3, 22, 2, with_reward),
            "step_count": torch.zeros(n, 1, dtype=torch.long),
            "phase": torch.zeros(n, 1, dtype=torch.long),
            **flags,
        }

    return TensorDict({**root(False), "next": root(True)}, [n])


def screened(capacity: int, window: torch.Tensor) -> ChangePointSampler:
    sampler = ChangePointSampler(capacity)
    sampler.mark_change()
    sampler.extend(window)
    return sampler


def prioritized(capacity: int, seed: int = 0) -> PrioritizedSampler:
    """A PrioritizedSampler over ``capacity`` slots, each with a random priority."""
    sampler = PrioritizedSampler(capacity, alpha=0.6, beta=0.4)
    sampler.extend(torch.arange(capacity))
    gen = torch.Generator().manual_seed(seed)
    sampler.update_priority(torch.arange(capacity), torch.rand(capacity, generator=gen) + 0.01)
    return sampler


def prioritized_step(sampler: PrioritizedSampler, storage, batch: int) -> None:
    """One prioritized minibatch: sample, then new priorities for the sampled slots."""
    index, _ = sampler.sample(storage, batch)
    sampler.update_priority(index, torch.rand(index.shape[0]) + 0.01)


def alternate(contenders: dict, calls: int, rounds: int) -> dict[str, float]:
    """Median microseconds per call of each contender, interleaved over ``rounds``."""
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for fn in contenders.values():
        for _ in range(max(10, calls // 10)):
            fn()
    for _ in range(rounds):
        for name, fn in contenders.items():
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            times[name].append((time.perf_counter() - start) / calls * 1e6)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="sample-cost benchmark")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--calls", type=int, default=2000, help="sampler-level calls per round")
    parser.add_argument("--rb-calls", type=int, default=50, help="buffer-level calls per round")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cap, bs = args.capacity, args.batch
    half = cap // 2

    storage = LazyTensorStorage(cap)
    filler = TensorDictReplayBuffer(storage=storage, batch_size=bs)
    chunk = min(cap, 100_000)
    for start in range(0, cap, chunk):
        filler.extend(transitions(min(chunk, cap - start)))

    random = RandomSampler()
    windows = {
        "screening_run": torch.arange(cap // 4, cap // 4 + half),
        "screening_wrapped": torch.arange(cap - cap // 4, cap - cap // 4 + half) % cap,
        "screening_scattered": torch.randperm(cap, generator=torch.Generator().manual_seed(0))[
            :half
        ],
    }
    samplers = {"not_screening": ChangePointSampler(cap)}
    samplers.update({k: screened(cap, w) for k, w in windows.items()})
    per = prioritized(cap)
    level1 = alternate(
        {"random": lambda: random.sample(storage, bs)}
        | {k: (lambda s=s: s.sample(storage, bs)) for k, s in samplers.items()}
        | {"prioritized": lambda: prioritized_step(per, storage, bs)},
        args.calls,
        args.rounds,
    )

    rb_random = TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=bs)
    buffers = {
        k: ScreenedReplayBuffer(storage=storage, sampler=s, batch_size=bs)
        for k, s in samplers.items()
    }
    level2 = alternate(
        {"random": rb_random.sample} | {k: rb.sample for k, rb in buffers.items()},
        args.rb_calls,
        args.rounds,
    )

    result = {"capacity": cap, "batch": bs}
    result["sampler_random_us"] = round(level1["random"], 2)
    for k in samplers:
        result[f"sampler_{k}_us"] = round(level1[k], 2)
        result[f"sampler_{k}_ratio"] = round(level1[k] / level1["random"], 3)
    result["buffer_random_us"] = round(level2["random"], 1)
    for k in buffers:
        result[f"buffer_{k}_us"] = round(level2[k], 1)
        result[f"buffer_{k}_ratio"] = round(level2[k] / level2["random"], 3)
    for level in ("sampler", "buffer"):
        ratios = [v for k, v in result.items() if k.startswith(level) and k.endswith("_ratio")]
        result[f"{level}_max_ratio"] = max(ratios)
    # TorchRL's PrioritizedSampler (sample + update_priority) against our costliest state
    result["sampler_prioritized_us"] = round(level1["prioritized"], 2)
    result["sampler_prioritized_ratio"] = round(level1["prioritized"] / level1["random"], 3)
    worst = max(level1[k] for k in samplers)
    result["prioritized_over_change_point"] = round(level1["prioritized"] / worst, 2)
    result.update(rounds=args.rounds, threads=args.threads)
    if not args.json:
        for k, v in result.items():
            print(f"{k:36s} {v}")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
