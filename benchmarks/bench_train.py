"""Training throughput: our runner against a TorchRL-reference MADDPG loop.

Both train both teams of VMAS dynamic simple_tag (3 hunters, 3 prey) with identical networks
(2x64), batch (1024), update schedule (one update per 100 env steps from 25,600 transitions
on) and number of worlds, for the same number of env steps. The reference is
``benchmarks/torchrl_reference.py`` (TorchRL's competitive multi-agent DDPG tutorial, with
critics over all agents as ours). Reported:

* ``ours_env_steps_per_s`` / ``reference_env_steps_per_s`` and ``speedup``: whole loops
  (collection, buffer, updates; no evaluation, as the reference has none), each in a fresh
  process, over the largest multiple of ``3 * num_envs`` episodes in ``--steps`` (the preset's
  change at one third must land on a batch); ``--loop-rounds`` pairs of them, ours then the
  reference (``loop_rounds``), the rates their medians and ``speedup`` the median of the
  pairs' ratios (one pair's ratio read 1.48 to 3.58 on one VM in an hour);
* ``ours_update_ms`` / ``reference_update_ms`` and ``update_speedup``: one update of every
  agent (sample, losses, backward, optimisers, soft update), medians over rounds that
  alternate between the two in one process (machine noise hits both alike);
* ``flop_floor_update_ms``: the update's matrix-product FLOPs (the 4A + 6C model) at the
  float32 rate of three large batched forward products of the update's layer sizes
  (``floors.floor_operands``; the update's own 26 products, replayed, run at about 0.8x that
  rate, ``matmuls_over_floor``) (``matmul_gflops``: the median of every
  measurement in the same alternating rounds, at each round's start and after each
  contender, as this VM's rate drifts by tens of percent within minutes;
  ``benchmarks/floors.py``);
* ``paper_scale_projected_s``: 750,000 env steps at our measured rates (collection per
  step, the loop's other overhead per step, and ``paper_scale_projected_updates`` updates:
  one per 100 steps once the buffer holds 25,600 transitions, 7,250 at the defaults;
  ``scheduled_updates``). It prices no evaluation;
* ``peak_rss_mb``: peak resident memory of our loop with a 1e6-transition buffer (the loop
  writes no checkpoint; the paper-scale run below keeps the defaults and does);
* ``update_over_floor``: ``ours_update_ms / flop_floor_update_ms``;
* ``paired_update_over_floor``, ``paired_compiled_update_over_floor`` and
  ``paired_update_speedup``: the same ratios taken round by round, then their median. Each
  round's update is priced at the matrix-product rate measured right before and right after
  it (their mean), and the reference's update runs right after ours. This VM flips between
  speeds within seconds (87 and 148 GFLOP/s in one minute), and a ratio of medians can pair
  a fast round's update with a slow round's floor. ``update_rounds`` gives what they are
  computed from: per contender (``ours``, ``reference``, ``matmuls``, ``kernels``,
  ``compiled``), each of the ``rounds`` rounds' ms and the rates measured right before and
  right after it;
* ``ours_compiled_update_ms``: the same update with ``compile=True`` (the losses under
  ``torch.compile``, ``ace_torchrl.modules.joint_fused``), in the same alternating rounds,
  after its compile (``compile_s``, in this process: a warm inductor cache makes it
  shorter); ``compiled_update_over_floor`` is it over the floor; ``compile_cold_s``: the
  same compile in a fresh process with an empty inductor cache (a machine's first compiled
  run; ``--no-cold-compile`` skips it);
* ``update_matmuls_ms``: our update's own matrix products alone (``update_matmuls``: every
  ``mm``/``bmm``/``baddbmm`` of one update, forward and backward, ``update_matmuls`` of them,
  recorded and replayed on operands of the same shapes and strides), in the same alternating
  rounds; ``matmuls_over_floor`` is it over the floor. The rest of ``ours_update_ms`` is
  everything but the products (elementwise kernels, autograd, dispatch, Adam, the soft update).
* ``update_matmuls_gflop``: those products' FLOPs, counted from their recorded shapes
  (``update_matmuls.flops``). They are fewer than ``update_gflop`` (the 4A + 6C model of
  ``update_flops``, which is an upper bound: the update skips products the model counts,
  gradients nothing reads and work its passes share). ``own_floor_update_ms`` is those FLOPs at ``matmul_gflops`` and
  ``update_over_own_floor`` is ``ours_update_ms`` over it: the stricter floor of the two.
* ``update_kernels_ms``: every operator of one update and its share of one sampling call
  (``update_kernel_ops`` of them: products, elementwise kernels, reductions, copies, views,
  Adam, the soft update), replayed alone in order, each on its producers' replayed outputs
  or on one recorded copy of an outside operand, in the same alternating rounds
  (``update_kernels``): the kernels without Python, TensorDict or autograd around them. ``kernels_over_floor`` (and ``paired_kernels_over_floor``, round
  by round) is it over the floor: a floor for any change that keeps these kernels.

And a real paper-scale run, not a projection: ``ace-torchrl train --preset ablation
--method ma-d --seed 0 --no-progress keep_checkpoints=false`` (30,000 episodes, the 1e6
buffer, every default) in a fresh process:

* ``paper_scale_measured_s``: its wall time end to end (process start to exit, imports
  included), ``paper_scale_train_s`` the run's own ``wall_s``, ``paper_scale_peak_rss_mb``
  its peak resident memory, ``paper_scale_updates`` / ``paper_scale_env_steps`` its counts;
* ``paper_scale_floor_s``: that run's updates at the FLOP floor plus its env steps at raw
  VMAS speed (``vmas.make_env`` stepping our scenario with random actions): its training
  steps at its ``num_envs`` worlds (``vmas_raw_env_steps_per_s``) and its evaluation's
  (``paper_scale_eval_env_steps``: the curve and the final cross-play) at its
  ``eval_episodes`` worlds (``vmas_raw_eval_env_steps_per_s``). It is priced at the run's
  own settings (``paper_scale_batch``, ``paper_scale_num_envs``,
  ``paper_scale_eval_episodes``: the preset's, or what ``--paper-args`` sets; this
  benchmark's ``--batch`` and ``--num-envs`` are the update rounds' and the loops'). The
  rates are measured in this process right before and right after the run (their means;
  the matrix-product rate is ``paper_scale_matmul_gflops``): this VM's rates drift by tens
  of percent within minutes;
* ``floor_ratio``: ``paper_scale_measured_s / paper_scale_floor_s``.

And the same run with ``compile=true`` (``--no-compiled`` skips it): ``paper_scale_compiled_*``
(its compile included) and ``compiled_floor_ratio`` against its own floor
(``paper_scale_compiled_floor_s``, its rates measured around it the same way).

    python benchmarks/bench_train.py --json      # last line: one JSON object
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # the benchmarks' own modules

from floors import (  # noqa: E402 (after the path insert)
    FloorRates,
    bracketed_run,
    floor_operands,
    floor_update_ms,
    matmul_gflops,
    rate_figure,
    run_floor_s,
    update_flops,
)
from fresh_runs import (  # noqa: E402 (after the path insert)
    OURS_LOOP,
    REFERENCE_LOOP,
    cold_compile_s,
    paper_scale_config,
    paper_scale_run,
    run_json,
)

PAPER_STEPS = 750_000


def scheduled_updates(
    env_steps: int,
    frames_per_batch: int,
    *,
    learning_starts: int,
    batch_size: int,
    buffer_size: int,
    update_every: int = 100,
) -> int:
    """The updates our runner makes in ``env_steps`` played in whole batches of
    ``frames_per_batch``: one per ``update_every`` env steps, credited batch by batch, once
    the buffer holds ``max(learning_starts, batch_size)`` transitions (``Run._train_step``).
    750,000 steps in the preset's batches of 500 x 25 make 7,250, not 7,500."""
    credit, held, done = 0.0, 0, 0
    for _ in range(env_steps // frames_per_batch):
        held = min(buffer_size, held + frames_per_batch)
        credit += frames_per_batch / update_every
        due = int(credit)
        credit -= due
        if held >= max(learning_starts, batch_size):
            done += due
    return done


def update_times_ms(num_envs: int, batch: int, rounds: int, compiled: bool = True) -> dict:
    """Median ms of one update: ours, ours compiled (``compile=True``), the reference's, and
    our update's matrix products alone (recorded, then replayed: ``update_matmuls``),
    measured in alternating rounds, and the floor's matrix-product rate (``gflops``) measured
    in the same rounds; how many products one update runs, and the compile's seconds."""
    sys.path.insert(0, str(HERE))
    from torchrl_reference import ReferenceMADDPG
    from update_kernels import Replay, record_kernels
    from update_matmuls import flops, record_matmuls, replay

    from ace_torchrl.data import PackTransitions, RowGatherStorage, ScreenedReplayBuffer
    from ace_torchrl.envs import make_tag_env
    from ace_torchrl.experiments.maddpg import MADDPG
    from ace_torchrl.experiments.runner import SAMPLE_CHUNK, minibatches

    env = make_tag_env("vmas", num_envs=num_envs, seed=0)
    agent = MADDPG(env)
    rb = ScreenedReplayBuffer(
        storage=RowGatherStorage(200_000), min_window=batch, transform=PackTransitions()
    )
    ref = ReferenceMADDPG(env, batch_size=batch, buffer_size=200_000)
    fused = MADDPG(env, compile=True) if compiled else None
    with torch.no_grad():
        ours_data = agent.layout.joint_transitions(env.rollout(25, agent.policy)).reshape(-1)
        ref_data = env.rollout(25, ref.policy).reshape(-1)
    while len(rb) < 8 * batch:
        rb.extend(ours_data)
        ref.buffer.extend(ref_data)

    def ours() -> None:  # the runner's hot path: SAMPLE_CHUNK minibatches per buffer call
        for sample in minibatches(rb, SAMPLE_CHUNK, batch):
            agent.update(sample)

    def ours_compiled() -> None:
        for sample in minibatches(rb, SAMPLE_CHUNK, batch):
            fused.update(sample)

    times: dict[str, list[float]] = {
        "ours": [],
        "reference": [],
        "matmuls": [],
        "kernels": [],
        "compiled": [],
        "gflops": [],
    }
    operands = floor_operands(batch)
    ours()  # warm-up
    compile_s = 0.0
    if fused is not None:
        start = time.perf_counter()
        fused.update(next(iter(minibatches(rb, 1, batch))))  # compiles
        compile_s = time.perf_counter() - start
        ours_compiled()
    for _ in range(3):
        ref.update()
    sample = next(iter(minibatches(rb, 1, batch)))
    calls = record_matmuls(lambda: agent.update(sample))
    products = replay(calls)
    products()
    # every operator of one update and of one sampling call, replayed on their operands
    update_ops = Replay(record_kernels(lambda: agent.update(sample)))
    sampling_ops = Replay(record_kernels(lambda: list(minibatches(rb, SAMPLE_CHUNK, batch))))
    n_ops = len(update_ops.calls) + len(sampling_ops.calls) / SAMPLE_CHUNK

    def kernels() -> None:  # what ours() runs, without the framework around the kernels
        sampling_ops()
        for _ in range(SAMPLE_CHUNK):
            update_ops()

    kernels.reset = lambda: (update_ops.reset(), sampling_ops.reset())
    kernels()
    runs = [
        ("ours", ours, SAMPLE_CHUNK, 1),
        ("reference", ref.update, 2, 2),
        ("matmuls", products, SAMPLE_CHUNK, SAMPLE_CHUNK),
        ("kernels", kernels, SAMPLE_CHUNK, 1),
    ]
    if fused is not None:
        runs.append(("compiled", ours_compiled, SAMPLE_CHUNK, 1))
    # the rates measured right before and right after each contender's round
    brackets: dict[str, list[tuple[float, float]]] = {name: [] for name, *_ in runs}
    for _ in range(rounds):
        # the floor's matrix-product rate, in the same rounds: the VM's rate drifts. It is
        # measured before and after each contender too, for per-round ratios to the floor
        # (the VM flips between speeds within seconds; a ratio of medians mixes them), and
        # the whole ratios' floor is the median of every measurement: one stalled measurement
        # (two OpenMP threads on a core another process holds ran 230x slow) cannot set it
        before = matmul_gflops(operands)
        times["gflops"].append(before)
        for name, fn, n, calls_n in runs:
            start = time.perf_counter()
            for _ in range(calls_n):
                fn()
            ms = (time.perf_counter() - start) / n * 1e3
            times[name].append(ms)
            if hasattr(fn, "reset"):
                fn.reset()  # outside the timed region
            after = matmul_gflops(operands)
            times["gflops"].append(after)
            brackets[name].append((before, after))
            before = after
    out = {k: statistics.median(v) for k, v in times.items() if v}

    def paired_over_floor(name: str) -> float:  # each round at the mean of the rates around it
        measured = zip(times[name], brackets[name], strict=True)
        return statistics.median(
            ms / floor_update_ms(batch, (b + a) / 2) for ms, (b, a) in measured
        )

    # the reference over ours, round by round (the two ran back to back)
    speedups = [r / o for r, o in zip(times["reference"], times["ours"], strict=True)]
    out["paired"] = {
        "update_over_floor": paired_over_floor("ours"),
        "update_speedup": statistics.median(speedups),
        "kernels_over_floor": paired_over_floor("kernels"),
    }
    if fused is not None:
        out["paired"]["compiled_update_over_floor"] = paired_over_floor("compiled")
    return {
        **out,
        "per_round": {name: {"ms": times[name], "gflops": brackets[name]} for name in brackets},
        "products": len(calls),
        "product_flops": flops(calls),
        "kernel_ops": n_ops,
        "compile_s": compile_s,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="training throughput benchmark")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    parser.add_argument("--num-envs", type=int, default=500)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=200_000, help="env steps of each whole loop")
    parser.add_argument("--buffer", type=int, default=1_000_000)
    parser.add_argument("--rounds", type=int, default=15, help="alternating update-timing rounds")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--loop-rounds", type=int, default=3, help="pairs of whole loops (ours, the reference)"
    )
    parser.add_argument(
        "--paper-args",
        default="",
        help="extra `ace-torchrl train` arguments for the paper-scale run (tests shrink it)",
    )
    parser.add_argument(
        "--no-paper", action="store_true", help="skip the real paper-scale run (~4 min)"
    )
    parser.add_argument("--paper-run-dir", default=None, help="keep the paper-scale run here")
    parser.add_argument(
        "--no-compiled", action="store_true", help="skip compile=True (update and paper run)"
    )
    parser.add_argument(
        "--no-cold-compile",
        action="store_true",
        help="skip timing a compile with an empty inductor cache (~20-75 s)",
    )
    args = parser.parse_args(argv)
    for flag in ("rounds", "loop_rounds"):
        if getattr(args, flag) < 1:
            parser.error(
                f"--{flag.replace('_', '-')} must be at least 1, got {getattr(args, flag)}"
            )
    # the paper-scale run's floor is priced at its own batch and worlds, which --paper-args
    # may change: resolved (and a field the floor cannot price refused) before any work
    extra = shlex.split(args.paper_args)
    config = None if args.no_paper else paper_scale_config(extra)
    torch.set_num_threads(args.threads)
    # whole episodes of every world, in a count whose one-third change lands on a batch
    unit = 3 * args.num_envs * 25
    steps = max(unit, args.steps - args.steps % unit)

    times = update_times_ms(args.num_envs, args.batch, args.rounds, not args.no_compiled)
    gflops = times["gflops"]
    floor_ms = floor_update_ms(args.batch, gflops)
    ours_ms, ref_ms, matmuls_ms = times["ours"], times["reference"], times["matmuls"]
    own_floor_ms = times["product_flops"] / (gflops * 1e9) * 1e3

    pairs = []  # whole loops in pairs, ours then the reference: their speed drifts too
    for _ in range(args.loop_rounds):
        with tempfile.TemporaryDirectory() as tmp:
            ours = run_json(
                OURS_LOOP.format(
                    threads=args.threads,
                    episodes=steps // 25,
                    num_envs=args.num_envs,
                    batch=args.batch,
                    buffer=args.buffer,
                    run_dir=str(Path(tmp) / "run"),
                )
            )
        ref = run_json(
            REFERENCE_LOOP.format(
                threads=args.threads,
                here=str(HERE),
                num_envs=args.num_envs,
                steps=steps,
                batch=args.batch,
                buffer=args.buffer,
            )
        )
        pairs.append(
            (ours, ref, ours["env_steps"] / ours["wall_s"], ref["env_steps"] / ref["wall_s"])
        )
    speedup = statistics.median(o / r for _, _, o, r in pairs)
    ours_rate = statistics.median(o for _, _, o, _ in pairs)
    ref_rate = statistics.median(r for _, _, _, r in pairs)
    ours = min(pairs, key=lambda p: abs(p[2] - ours_rate))[0]  # the median run (odd counts)
    ref = pairs[0][1]
    loops_rss = max(p[0]["peak_rss_mb"] for p in pairs)
    # 750k env steps: collection at its measured rate, one update (measured) per 100 steps,
    # and the loop's remaining overhead per env step (buffer writes, bookkeeping) as measured
    collect_s = ours["env_steps"] / ours["collect_steps_per_s"]
    other_per_step = (
        max(0.0, ours["wall_s"] - collect_s - ours["updates"] * ours_ms / 1e3) / ours["env_steps"]
    )
    projected_updates = scheduled_updates(
        PAPER_STEPS,
        args.num_envs * 25,
        learning_starts=min(25_600, args.buffer),  # the loop's (fresh_runs.OURS_LOOP)
        batch_size=args.batch,
        buffer_size=args.buffer,
    )
    projected = PAPER_STEPS / ours["collect_steps_per_s"] + projected_updates * ours_ms / 1e3
    projected += PAPER_STEPS * other_per_step
    paper = compiled_paper = None
    if not args.no_paper:
        paper_batch = config.batch_size
        rates = FloorRates(
            config.num_envs, paper_batch, eval_worlds=config.eval_episodes, reward=config.reward
        )
        paper, paper_gflops, raw_rate, eval_rate = bracketed_run(
            rates, lambda: paper_scale_run(extra, args.threads, args.paper_run_dir)
        )
        floor_s = run_floor_s(paper, paper_batch, paper_gflops, raw_rate, eval_rate)
        if not args.no_compiled:
            compiled_paper, c_gflops, c_raw, c_eval = bracketed_run(
                rates, lambda: paper_scale_run([*extra, "compile=true"], args.threads)
            )
            compiled_floor_s = run_floor_s(compiled_paper, paper_batch, c_gflops, c_raw, c_eval)
    result = {
        "ours_env_steps_per_s": round(ours_rate, 1),
        "reference_env_steps_per_s": round(ref_rate, 1),
        "speedup": round(speedup, 2),
        "ours_update_ms": round(ours_ms, 2),
        "reference_update_ms": round(ref_ms, 2),
        "update_speedup": round(ref_ms / ours_ms, 2),
        "flop_floor_update_ms": round(floor_ms, 2),
        "matmul_gflops": rate_figure(gflops),
        "update_gflop": round(update_flops(args.batch) / 1e9, 3),
        "num_envs": args.num_envs,
        "update_every": 100,
        "batch": args.batch,
        "loop_env_steps": steps,
        "ours_updates": ours["updates"],
        "reference_updates": ref["updates"],
        "paper_scale_projected_s": round(projected, 1),
        "paper_scale_projected_updates": projected_updates,
        "peak_rss_mb": round(loops_rss, 1),
        "loop_rounds": args.loop_rounds,
        "buffer": args.buffer,
        "threads": args.threads,
        "update_over_floor": round(ours_ms / floor_ms, 2),
        "update_matmuls_ms": round(matmuls_ms, 2),
        "update_matmuls": times["products"],
        "matmuls_over_floor": round(matmuls_ms / floor_ms, 2),
        "update_matmuls_gflop": round(times["product_flops"] / 1e9, 3),
        "update_kernels_ms": round(times["kernels"], 2),
        "update_kernel_ops": round(times["kernel_ops"], 1),
        "kernels_over_floor": round(times["kernels"] / floor_ms, 2),
        "own_floor_update_ms": round(own_floor_ms, 2),
        "update_over_own_floor": round(ours_ms / own_floor_ms, 2),
        **{f"paired_{k}": round(v, 2) for k, v in times["paired"].items()},
        "rounds": args.rounds,
        "update_rounds": {
            name: {
                "ms": [round(ms, 3) for ms in r["ms"]],
                "gflops": [[rate_figure(b), rate_figure(a)] for b, a in r["gflops"]],
            }
            for name, r in times["per_round"].items()
        },
    }
    if "compiled" in times:
        result.update(
            ours_compiled_update_ms=round(times["compiled"], 2),
            compiled_update_over_floor=round(times["compiled"] / floor_ms, 2),
            compile_s=round(times["compile_s"], 1),
        )
        if not args.no_cold_compile:
            cold = cold_compile_s(args.num_envs, args.batch, args.threads)
            result["compile_cold_s"] = round(cold, 1)
    if paper is not None:
        result.update(
            paper_scale_measured_s=round(paper["wall_s"], 2),
            paper_scale_train_s=round(paper["train_s"], 1),
            paper_scale_peak_rss_mb=round(paper["peak_rss_mb"], 1),
            paper_scale_updates=paper["updates"],
            paper_scale_env_steps=paper["env_steps"],
            paper_scale_eval_env_steps=paper["eval_env_steps"],
            paper_scale_episodes=paper["episodes"],
            paper_scale_batch=paper_batch,
            paper_scale_num_envs=config.num_envs,
            paper_scale_eval_episodes=config.eval_episodes,
            vmas_raw_env_steps_per_s=round(raw_rate, 1),
            vmas_raw_eval_env_steps_per_s=round(eval_rate, 1),
            paper_scale_matmul_gflops=rate_figure(paper_gflops),
            paper_scale_floor_s=round(floor_s, 3),
            floor_ratio=round(paper["wall_s"] / floor_s, 2),
        )
    if compiled_paper is not None:
        result.update(
            paper_scale_compiled_measured_s=round(compiled_paper["wall_s"], 2),
            paper_scale_compiled_train_s=round(compiled_paper["train_s"], 1),
            paper_scale_compiled_peak_rss_mb=round(compiled_paper["peak_rss_mb"], 1),
            paper_scale_compiled_updates=compiled_paper["updates"],
            paper_scale_compiled_matmul_gflops=rate_figure(c_gflops),
            paper_scale_compiled_vmas_raw_env_steps_per_s=round(c_raw, 1),
            paper_scale_compiled_vmas_raw_eval_env_steps_per_s=round(c_eval, 1),
            paper_scale_compiled_floor_s=round(compiled_floor_s, 3),
            compiled_floor_ratio=round(compiled_paper["wall_s"] / compiled_floor_s, 2),
        )
    if not args.json:
        for k, v in result.items():
            print(f"{k:28s} {v}")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
