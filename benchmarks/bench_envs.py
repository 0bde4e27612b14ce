"""Environment throughput: our TorchRL envs against the raw simulators they wrap.

* VMAS: ``vmas.make_env`` stepping our scenario with the same options through VMAS's own
  API ("raw") against ``make_tag_env("vmas")`` stepped by TorchRL's ``step_and_maybe_reset``
  (what a collector does) at 512 worlds. Stock VMAS ``simple_tag`` (walls, 10 substeps) is
  reported beside it for context.
* mpe2: ``mpe2.simple_tag_v3.parallel_env`` stepping one world ("raw") against
  ``make_tag_env("mpe")`` over N worlds: world-steps per second in both cases. TorchRL's ``PettingZooWrapper``
  around the raw env is reported for context.
* mpe2 as a run uses it (``--mpe-run-envs`` worlds, the paper's shaped reward, the
  ``agents_bunker`` bunker): the vectorized step (every world at once as arrays, bitwise
  mpe2's results) against mpe2's ``World`` objects stepped one by one (``vectorized=False``).

Every measurement uses precomputed actions, resets every 25 steps, and alternates the
contenders over several rounds (the median of each is reported) so that machine noise hits
both alike.

    python benchmarks/bench_envs.py --json      # last line: one JSON object
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np
import torch

from ace_torchrl.envs import get_preset, make_tag_env
from ace_torchrl.envs.vmas_tag import VmasDynamicTag

HORIZON = 25


def _timed(fn, steps: int) -> float:
    start = time.perf_counter()
    fn(steps)
    return time.perf_counter() - start


def vmas_raw(num_envs: int, phases, stock: bool, **options):
    """A runner of raw VMAS steps: the stock ``simple_tag``, or our scenario with
    ``options`` (its reward shaping, say) as ``make_env`` takes them."""
    import vmas

    if stock:
        env = vmas.make_env(
            "simple_tag",
            num_envs=num_envs,
            seed=0,
            num_good_agents=3,
            num_adversaries=3,
            num_landmarks=2,
        )
    else:
        env = vmas.make_env(
            VmasDynamicTag(),
            num_envs=num_envs,
            seed=0,
            clamp_actions=True,
            phases=phases,
            mpe_faithful=True,
            **options,
        )
    gen = torch.Generator().manual_seed(0)
    actions = [torch.rand(num_envs, 2, generator=gen) * 2 - 1 for _ in env.agents]
    env.reset()

    def run(steps: int) -> None:
        for t in range(steps):
            env.step(actions)
            if (t + 1) % HORIZON == 0:
                env.reset()

    return run


def torchrl_env_runner(env):
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for group in ("adversary", "agent"):
        spec = env.full_action_spec[group, "action"]
        td[group, "action"] = spec.space.low + (spec.space.high - spec.space.low) * torch.rand(
            spec.shape, generator=gen
        )
    actions = td.select(("adversary", "action"), ("agent", "action")).clone()
    state = {"td": td}

    def run(steps: int) -> None:
        td = state["td"]
        for _ in range(steps):
            _, td = env.step_and_maybe_reset(td)
            td.update(actions)
        state["td"] = td

    return run


def mpe_raw():
    from mpe2 import simple_tag_v3

    env = simple_tag_v3.parallel_env(
        num_good=3, num_adversaries=3, num_obstacles=2, max_cycles=HORIZON, continuous_actions=True
    )
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = {a: rng.random(5, dtype=np.float32) for a in env.agents}

    def run(steps: int) -> None:
        for _ in range(steps):
            _, _, _, trunc, _ = env.step(actions)
            if any(trunc.values()):
                env.reset()

    return run


def mpe_pettingzoo_wrapper():
    from mpe2 import simple_tag_v3
    from torchrl.envs import PettingZooWrapper

    env = PettingZooWrapper(
        simple_tag_v3.parallel_env(
            num_good=3,
            num_adversaries=3,
            num_obstacles=2,
            max_cycles=HORIZON,
            continuous_actions=True,
        ),
        group_map={
            "adversary": [f"adversary_{i}" for i in range(3)],
            "agent": [f"agent_{i}" for i in range(3)],
        },
        seed=0,
    )
    return torchrl_env_runner(env)


def alternate(contenders: dict, steps: int, rounds: int) -> dict[str, float]:
    """Median seconds per ``steps`` steps of each contender, interleaved over ``rounds``."""
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for fn in contenders.values():
        fn(HORIZON)  # warm-up
    for _ in range(rounds):
        for name, fn in contenders.items():
            times[name].append(_timed(fn, steps))
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description="environment throughput benchmark")
    parser.add_argument("--json", action="store_true", help="print one JSON object last")
    parser.add_argument("--vmas-envs", type=int, default=512)
    parser.add_argument("--mpe-envs", type=int, default=32)
    parser.add_argument("--mpe-run-envs", type=int, default=500, help="worlds of a real run")
    parser.add_argument(
        "--mpe-run-rounds", type=int, default=3, help="rounds of the world-by-world contender"
    )
    parser.add_argument("--steps", type=int, default=100, help="steps per round")
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    phases = get_preset("ablation").phases

    vmas_ours_env = make_tag_env("vmas", num_envs=args.vmas_envs, phases=phases, seed=0)
    vmas_t = alternate(
        {
            "raw": vmas_raw(args.vmas_envs, phases, stock=False),
            "ours": torchrl_env_runner(vmas_ours_env),
        },
        args.steps,
        args.rounds,
    )
    stock_t = alternate(
        {"stock": vmas_raw(args.vmas_envs, phases, stock=True)},
        args.steps,
        max(1, args.rounds // 3),
    )

    mpe_ours_env = make_tag_env("mpe", num_envs=args.mpe_envs, phases=phases, seed=0)
    mpe_steps = max(HORIZON, args.steps // 4)
    mpe_t = alternate(
        {
            "raw": mpe_raw(),
            "ours": torchrl_env_runner(mpe_ours_env),
            "pz": mpe_pettingzoo_wrapper(),
        },
        mpe_steps,
        args.rounds,
    )

    from ace_torchrl.envs.presets import REWARDS

    bunker = get_preset("agents_bunker")
    run_envs = {
        vec: bunker.make_env(
            "mpe", num_envs=args.mpe_run_envs, seed=0, vectorized=vec, **REWARDS["shaped"]
        )
        for vec in (True, False)
    }
    run_t = alternate(
        {vec: torchrl_env_runner(env) for vec, env in run_envs.items()},
        HORIZON,
        args.mpe_run_rounds,
    )
    run_rates = {vec: args.mpe_run_envs * HORIZON / t for vec, t in run_t.items()}

    vmas_raw_rate = args.vmas_envs * args.steps / vmas_t["raw"]
    vmas_ours_rate = args.vmas_envs * args.steps / vmas_t["ours"]
    mpe_raw_rate = mpe_steps / mpe_t["raw"]
    # world-steps per second TorchRL receives (N worlds, each stepped mpe_steps times)
    mpe_ours_rate = args.mpe_envs * mpe_steps / mpe_t["ours"]
    result = {
        "vmas_num_envs": args.vmas_envs,
        "vmas_raw_steps_per_s": round(vmas_raw_rate),
        "vmas_ours_steps_per_s": round(vmas_ours_rate),
        "vmas_ratio": round(vmas_ours_rate / vmas_raw_rate, 3),
        "vmas_stock_simple_tag_steps_per_s": round(args.vmas_envs * args.steps / stock_t["stock"]),
        "mpe_num_envs": args.mpe_envs,
        "mpe_raw_steps_per_s": round(mpe_raw_rate),
        "mpe_ours_steps_per_s": round(mpe_ours_rate),
        "mpe_ratio": round(mpe_ours_rate / mpe_raw_rate, 3),
        "mpe_pettingzoo_wrapper_ratio": round((mpe_steps / mpe_t["pz"]) / mpe_raw_rate, 3),
        "mpe_run_num_envs": args.mpe_run_envs,
        "mpe_run_vectorized_steps_per_s": round(run_rates[True], 1),
        "mpe_run_world_by_world_steps_per_s": round(run_rates[False], 1),
        "mpe_run_vectorized_speedup": round(run_rates[True] / run_rates[False], 1),
        "steps_per_round": args.steps,
        "rounds": args.rounds,
        "threads": args.threads,
        "machine": platform.processor() or platform.machine(),
    }
    if not args.json:
        for k, v in result.items():
            print(f"{k:36s} {v}")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
