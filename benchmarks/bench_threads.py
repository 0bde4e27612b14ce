"""How the MADDPG update spends the cores: one update on every core, on one, and side by side.

``bench_train.py`` prices one update at the FLOP floor of every core: the matrix-product rate
at ``--threads`` torch threads. On this 2-core VM the update's matrix products run about 1.9x
faster on two threads than on one, and its other kernels hardly faster (docs/performance.md).
This benchmark measures, in alternating rounds, the paper-scale update
(batch 1024, both teams, 2x64 networks) three ways:

* ``update_over_floor``: one agent's updates one after the other, at ``--threads`` threads;
* ``one_thread_update_over_floor``: the same agent's updates at one torch thread;
* ``side_by_side_update_over_floor``: ``--threads`` worker processes updating at the same
  time, each with one torch thread and an agent and a buffer of its own, per update: what
  the updates of ``ace-torchrl sweep``'s default (one one-thread run per core) cost.

Every contender runs the runner's hot path, ``bench_train.py``'s ``ours``: minibatches drawn
``SAMPLE_CHUNK`` at a time from a full buffer of ``--capacity`` transitions, each agent from
a buffer of its own as separate runs have, then one update per minibatch. Each ratio is the
median of the rounds' own ratios, each round's floor measured at ``--threads`` threads right
before and after its contenders. ``sample_share`` is the drawing's share of an update's time.

    python benchmarks/bench_threads.py --json      # last line: one JSON object
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from floors import floor_operands, floor_update_ms, matmul_gflops, rate_figure

from ace_torchrl.data import PackTransitions, RowGatherStorage, ScreenedReplayBuffer
from ace_torchrl.envs import make_tag_env
from ace_torchrl.experiments.maddpg import MADDPG
from ace_torchrl.experiments.runner import SAMPLE_CHUNK, minibatches


def make_agent(env, seed: int = 0) -> MADDPG:
    """A paper-scale agent (2x64 networks) initialised from ``seed``."""
    torch.manual_seed(seed)
    return MADDPG(env)


def fill_buffer(env, agent: MADDPG, capacity: int, batch: int) -> ScreenedReplayBuffer:
    """A packed buffer of ``capacity`` slots, full of one rollout's transitions repeated."""
    rb = ScreenedReplayBuffer(
        storage=RowGatherStorage(capacity), min_window=batch, transform=PackTransitions()
    )
    with torch.no_grad():
        data = agent.layout.joint_transitions(env.rollout(25, agent.policy)).reshape(-1)
    while len(rb) < capacity:
        rb.extend(data[: capacity - len(rb)])
    return rb


def hot_path(agent: MADDPG, rb: ScreenedReplayBuffer, updates: int, batch: int) -> None:
    """The runner's: ``updates`` minibatches of ``batch`` from ``rb``, one update each."""
    for sample in minibatches(rb, updates, batch):
        agent.update(sample)


class SideBySide:
    """``n`` worker processes, each with one torch thread and an agent and a buffer of its
    own (built as in :func:`main`), that run the hot path on cue, all at once: what a sweep's
    one-thread runs do. Calling it runs one round and returns its wall seconds."""

    def __init__(self, n: int, *, num_envs: int, capacity: int, updates: int, batch: int) -> None:
        argv = [sys.executable, __file__, "--worker", "--num-envs", str(num_envs)]
        argv += ["--capacity", str(capacity), "--updates", str(updates), "--batch", str(batch)]
        self.logs = [tempfile.TemporaryFile() for _ in range(n)]  # noqa: SIM115 (closed by close)
        self.procs = [
            subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log)
            for log in self.logs
        ]

    def wait_ready(self) -> None:
        """Block until every worker has built its agent and buffer and warmed up."""
        for proc in self.procs:
            self._wait(proc)

    def _wait(self, proc: subprocess.Popen) -> None:
        """Read ``proc``'s output up to its next ``BENCH`` line; raise if it died first."""
        for line in proc.stdout:
            if line.startswith(b"BENCH"):
                return
        log = self.logs[self.procs.index(proc)]
        log.seek(0)
        raise RuntimeError(f"a worker died (exit {proc.wait()}):\n{log.read().decode()[-3000:]}")

    def __call__(self) -> float:
        start = time.perf_counter()
        for proc in self.procs:
            proc.stdin.write(b"go\n")
            proc.stdin.flush()
        for proc in self.procs:
            self._wait(proc)
        return time.perf_counter() - start

    def close(self) -> None:
        """End the workers (their loop ends with their input) and close their pipes."""
        for proc in self.procs:
            with contextlib.suppress(BrokenPipeError):  # it died with input unread
                proc.stdin.close()
        for proc, log in zip(self.procs, self.logs, strict=True):
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            proc.stdout.close()
            log.close()


def _worker(args: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    env = make_tag_env("vmas", num_envs=args.num_envs, seed=0)
    agent = make_agent(env)
    rb = fill_buffer(env, agent, args.capacity, args.batch)
    hot_path(agent, rb, args.updates, args.batch)  # warm-up
    print("BENCH ready", flush=True)
    for _ in sys.stdin:  # one round per line; the caller times the rounds
        hot_path(agent, rb, args.updates, args.batch)
        print("BENCH done", flush=True)


def _ms(fn: Callable[[], None], updates: int) -> float:
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) / updates * 1e3


def _measure(args: argparse.Namespace, side: SideBySide) -> dict:
    """The alternating rounds; the JSON object's fields."""
    n, batch = args.updates, args.batch
    torch.set_num_threads(args.threads)
    env = make_tag_env("vmas", num_envs=args.num_envs, seed=0)
    agent = make_agent(env)
    rb = fill_buffer(env, agent, args.capacity, batch)
    side.wait_ready()
    operands = floor_operands(batch)
    # name: (this process's torch threads, ms per update)
    contenders = {
        "update": (args.threads, lambda: _ms(lambda: hot_path(agent, rb, n, batch), n)),
        "one_thread_update": (1, lambda: _ms(lambda: hot_path(agent, rb, n, batch), n)),
        "side_by_side_update": (args.threads, lambda: side() / (n * args.threads) * 1e3),
        "sample": (args.threads, lambda: _ms(lambda: list(minibatches(rb, n, batch)), n)),
    }
    for threads, fn in contenders.values():  # warm-up
        torch.set_num_threads(threads)
        fn()
    times: dict[str, list[float]] = {k: [] for k in (*contenders, "gflops")}
    ratios: dict[str, list[float]] = {k: [] for k in contenders if k != "sample"}
    speedups: list[float] = []
    for _ in range(args.rounds):
        before = matmul_gflops(operands)
        round_ms = {}
        for name, (threads, fn) in contenders.items():
            torch.set_num_threads(threads)
            round_ms[name] = fn()
        torch.set_num_threads(args.threads)
        after = matmul_gflops(operands)
        floor = floor_update_ms(batch, (before + after) / 2)
        times["gflops"].append((before + after) / 2)
        for name, ms in round_ms.items():
            times[name].append(ms)
            if name in ratios:
                ratios[name].append(ms / floor)
        speedups.append(round_ms["update"] / round_ms["side_by_side_update"])
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "threads": args.threads,
        "batch": batch,
        "capacity": args.capacity,
        "rounds": args.rounds,
        "matmul_gflops": rate_figure(med["gflops"]),
        "flop_floor_update_ms": round(floor_update_ms(batch, med["gflops"]), 3),
        **{f"{k}_ms": round(med[k], 3) for k in contenders},
        **{f"{k}_over_floor": round(statistics.median(v), 3) for k, v in ratios.items()},
        "side_by_side_speedup": round(statistics.median(speedups), 3),
        "sample_share": round(med["sample"] / med["update"], 3),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="the update on every core, on one, side by side")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    parser.add_argument("--threads", type=int, default=2, help="cores, and side-by-side agents")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--capacity", type=int, default=1_000_000, help="the buffer sampled")
    parser.add_argument("--updates", type=int, default=2 * SAMPLE_CHUNK, help="per contender")
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--num-envs", type=int, default=512)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    for name in ("threads", "batch", "capacity", "updates", "rounds", "num_envs"):
        if getattr(args, name) < 1:
            parser.error(
                f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}"
            )
    if args.capacity < args.batch:
        parser.error(f"--capacity must be at least --batch ({args.batch}), got {args.capacity}")

    if args.worker:
        _worker(args)
        return {}

    # the workers first: they build theirs while this process builds its own
    side = SideBySide(
        args.threads,
        num_envs=args.num_envs,
        capacity=args.capacity,
        updates=args.updates,
        batch=args.batch,
    )
    try:
        result = _measure(args, side)
    finally:
        side.close()
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return result


if __name__ == "__main__":
    main()
