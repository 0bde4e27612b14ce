"""The FLOP-and-raw-speed floor that ``bench_train.py`` measures runs against.

``update_flops`` models one MADDPG update's matrix-product FLOPs (4A + 6C: 1.40x the
products the update runs, which skip input gradients nothing reads and share the critics'
first layer). The floor's two rates are the float32 rate of three large batched forward
products of the update's layer sizes (``floor_operands``, ``matmul_gflops``; the update's own
products, replayed, reach about 0.8x it) and raw VMAS stepping our scenario with the run's
reward (:class:`FloorRates`). This VM's rates drift by tens of
percent within minutes, so ``bench_train.py`` measures them when the run they price runs:
in the update's alternating rounds, and right before and after each paper-scale run
(:func:`bracketed_run`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent

Operands = tuple[int, list[tuple[torch.Tensor, torch.Tensor]]]


def floor_operands(batch: int, hidden: int = 64, in_critic: int = 150, n: int = 6) -> Operands:
    """The update's three large batched products: their FLOPs and random operands."""
    shapes = [(n, batch, in_critic, hidden), (n, batch, hidden, hidden), (n, batch, 24, hidden)]
    flops = sum(2 * b * m * k * o for b, m, k, o in shapes)
    return flops, [(torch.randn(b, m, k), torch.randn(b, k, o)) for b, m, k, o in shapes]


def matmul_gflops(operands: Operands, repeats: int = 3) -> float:
    """Float32 rate of ``operands``' products (best of ``repeats`` runs of 20 calls each)."""
    flops, tensors = operands
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(20):
            for x, w in tensors:
                torch.bmm(x, w)
        best = min(best, (time.perf_counter() - start) / 20)
    return flops / best / 1e9


def rate_figure(gflops: float) -> float:
    """``gflops`` to four significant digits, for the JSON: a rate a stalled VM cut to 0.6
    GFLOP/s keeps the precision of one at 120 (a decimal place alone would lose 8%)."""
    return float(f"{gflops:.4g}")


def update_flops(
    batch: int, obs: int = 24, act: int = 2, hidden: int = 64, n: int = 6, critic_in: int = 150
) -> float:
    """Matrix-product FLOPs of one MADDPG update of all ``n`` agents.

    A = all actors' forward, C = all critics' forward. Target: A + C. Critic step: C forward
    + 2C backward. Actor step: A + C forward, C backward to the actions, 2A backward.
    Total 4A + 6C.
    """
    a = 2 * batch * n * (obs * hidden + hidden * hidden + hidden * act)
    c = 2 * batch * n * (critic_in * hidden + hidden * hidden + hidden)
    return 4 * a + 6 * c


def floor_update_ms(batch: int, gflops: float) -> float:
    """One update's ms at the FLOP floor: ``update_flops`` at ``gflops``."""
    return update_flops(batch) / (gflops * 1e9) * 1e3


class FloorRates:
    """The floor's rates, measured on demand: the matrix-product rate of
    :func:`floor_operands` at ``batch`` (``matmul_gflops``) and raw VMAS stepping our
    scenario with ``reward``'s shaping (:data:`~ace_torchrl.envs.presets.REWARDS`) and random
    actions,
    ``num_envs`` worlds and, where a run evaluates in another number of worlds,
    ``eval_worlds`` (best of ``repeats`` runs of ``steps`` steps)."""

    def __init__(
        self,
        num_envs: int,
        batch: int,
        steps: int = 200,
        repeats: int = 3,
        eval_worlds: int | None = None,
        reward: str = "shaped",
    ) -> None:
        sys.path.insert(0, str(HERE))
        from bench_envs import vmas_raw

        from ace_torchrl.envs import get_preset
        from ace_torchrl.envs.presets import REWARDS

        self.steps, self.repeats = steps, repeats
        self.operands = floor_operands(batch)
        phases = get_preset("ablation").phases
        self._worlds = [num_envs] if eval_worlds in (None, num_envs) else [num_envs, eval_worlds]
        shaping = REWARDS[reward]  # the run's own reward: the shaping costs steps
        self._vmas = [vmas_raw(n, phases, stock=False, **shaping) for n in self._worlds]
        for vmas in self._vmas:
            vmas(25)  # warm-up

    def vmas(self) -> tuple[float, float]:
        """Raw VMAS env steps per second now: at ``num_envs`` worlds, and at ``eval_worlds``
        (the same figure where they are one count)."""
        rates = []
        for worlds, vmas in zip(self._worlds, self._vmas, strict=True):
            best = float("inf")
            for _ in range(self.repeats):
                start = time.perf_counter()
                vmas(self.steps)
                best = min(best, time.perf_counter() - start)
            rates.append(self.steps * worlds / best)
        return rates[0], rates[-1]

    def measure(self) -> tuple[float, float, float]:
        """``(matmul GFLOP/s, raw VMAS env steps/s, the same at the evaluation's worlds)``."""
        return (matmul_gflops(self.operands), *self.vmas())


def bracketed_run(rates: FloorRates, run) -> tuple[dict, float, float, float]:
    """``run()``'s result with the floor's rates (:meth:`FloorRates.measure`) measured right
    before and right after it (their means): this VM's rates drift by tens of percent within
    minutes, so a floor measured at another time than its run does not describe it."""
    before = rates.measure()
    result = run()
    after = rates.measure()
    return (result, *((b + a) / 2 for b, a in zip(before, after, strict=True)))


def run_floor_s(
    paper: dict, batch: int, gflops: float, raw_rate: float, eval_rate: float | None = None
) -> float:
    """A paper-scale run's floor: its updates at ``batch`` and ``gflops``, its training env
    steps at ``raw_rate`` and its evaluation's at ``eval_rate`` (``raw_rate`` if not given)."""
    eval_rate = raw_rate if eval_rate is None else eval_rate
    return (
        paper["updates"] * floor_update_ms(batch, gflops) / 1e3
        + paper["env_steps"] / raw_rate
        + paper["eval_env_steps"] / eval_rate
    )
