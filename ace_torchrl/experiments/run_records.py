"""What a run records: its ``metrics.csv`` rows, its evaluation curve, its summary.

Mixed into :class:`~ace_torchrl.experiments.runner.Run`; it reads the run's attributes.
"""

from __future__ import annotations

import math
import os
import platform
import resource
import sys
import time
import warnings
from functools import cache
from typing import Any

import torch

from ace_torchrl.data import ScreenedReplayBuffer
from ace_torchrl.experiments.config import EVAL_SEED_OFFSET
from ace_torchrl.experiments.evaluation import PAIRINGS, TEAMS, evaluate

__all__ = [
    "AW_STAT_KEYS",
    "METRIC_COLUMNS",
    "Records",
    "match_threads_of",
    "platform_change",
    "platform_info",
    "warn_of_another_platform",
]


AW_STAT_KEYS: tuple[str, ...] = ("q05", "q50", "q95", "low_frac", "high_frac")

METRIC_COLUMNS: tuple[str, ...] = (
    "episodes",
    "env_steps",
    "phase",
    "episodes_in_row",
    "hunters_return",
    "prey_return",
    "updates",
    "updates_skipped",
    "loss_actor",
    "loss_value",
    "aw_active",
    "aw_weight_mean",
    "aw_weight_abs_mean",
    "aw_redrawn_frac",
    # per team: the AW weights' 5/50/95% quantiles and the fractions at the mode's bounds
    *(f"aw_weight_{k}_{team}" for team in ("hunters", "prey") for k in AW_STAT_KEYS),
    "aw_benchmark_hunters",
    "aw_benchmark_prey",
    "es_screening",
    "es_window",
    "buffer_len",
    "noise_sigma",
    "env_steps_per_s",
    "wall_s",
    # the deterministic evaluation curve (both teams trained, no noise), every eval_every
    # episodes in the phase just played: what the metrics read (DESIGN.md section 4)
    "eval_TT_hunters",
    "eval_TT_prey",
)


def peak_rss_mb() -> float:
    """This process's peak resident memory, in MiB: ``VmHWM``, the peak of its own address
    space since it started. (``getrusage``'s ``ru_maxrss`` also carries the peak of the
    process it was started from across ``exec`` on Linux, so a run started by a 1.5 GB
    parent read 1.5 GB.) ``ru_maxrss`` where there is no ``/proc`` (KiB on Linux, bytes on
    macOS)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024, 1)
    except (OSError, ValueError, IndexError):
        pass
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(rss / (2**20 if sys.platform == "darwin" else 1024), 1)


class Records:
    """The rows, the evaluation and the summary of :class:`~ace_torchrl.experiments.runner.Run`."""

    def _row(self, phase, finished, losses, n_updates, skipped, start) -> dict[str, Any]:
        nan = float("nan")
        aw = self.agent.aw
        row: dict[str, Any] = {
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "phase": phase,
            "episodes_in_row": finished["count"],
            "hunters_return": finished.get("hunters", nan),
            "prey_return": finished.get("prey", nan),
            "updates": self.updates,
            "updates_skipped": skipped,
            "loss_actor": losses.get("loss_actor", nan),
            "loss_value": losses.get("loss_value", nan),
            "aw_active": int(aw.active) if aw is not None else "",
            "aw_weight_mean": losses.get("weight_mean", nan) if aw is not None else nan,
            "aw_weight_abs_mean": losses.get("weight_abs_mean", nan) if aw is not None else nan,
            "aw_redrawn_frac": losses.get("weight_redrawn_frac", nan) if aw is not None else nan,
            "buffer_len": len(self.buffer),
            "wall_s": time.perf_counter() - start,
        }
        if aw is not None:
            for group, team in TEAMS.items():
                value = aw.benchmark.benchmarks[group].value
                row[f"aw_benchmark_{team}"] = nan if value is None else value
                for k in AW_STAT_KEYS:
                    row[f"aw_weight_{k}_{team}"] = losses.get(f"weight_{k}_{group}", nan)
        if isinstance(self.buffer, ScreenedReplayBuffer):
            row["es_screening"] = int(self.buffer.screening)
            row["es_window"] = self.buffer.window_size
        module = self.noise[0]
        row["noise_sigma"] = float(module.sigma if hasattr(module, "sigma") else module.eps)
        return row

    # ---------------------------------------------------------------- evaluation
    def _maybe_evaluate(self, phase: int) -> dict[str, float]:
        """The evaluation curve's point when one is due: both teams trained, no noise."""
        if self._next_eval is None or self.episodes < self._next_eval:
            return {}
        while self._next_eval <= self.episodes:
            self._next_eval += self.config.eval_every
        result = self.evaluate(PAIRINGS[0][1], phase=phase)
        return {f"eval_TT_{team}": value for team, value in result.items()}

    def evaluate(self, trained: tuple[str, ...], *, phase: int | None = None) -> dict[str, float]:
        """Deterministic evaluation in ``phase`` (default: the current one); see :func:`evaluate`."""
        if self._eval_env is None:
            cfg = self.config
            self._eval_env = self._make_env(
                num_envs=cfg.eval_episodes, seed=cfg.seed + EVAL_SEED_OFFSET
            )
        phase = self.hook.phase if phase is None else phase
        return evaluate(self._eval_env, self.agent, phase=phase, trained=trained)

    def _note_platform(self) -> None:
        """Record the platform the run plays on from here, where it is not the last one's
        (a resume on another CPU, torch or thread count): ``summary.json``'s ``platforms``."""
        now = platform_info()
        last = self._platforms[-1] if self._platforms else None
        if last is None or platform_change(last, now):
            self._platforms.append({"from_episode": self.episodes, **now})

    # ------------------------------------------------------------------- summary
    def _summary(self, wall: float) -> dict[str, Any]:
        phases = []
        for p in range(len(self.preset.phases)):
            returns = self._returns.get(p, {})
            n = len(returns.get("hunters", []))
            tail = max(1, math.ceil(0.1 * n)) if n else 0
            entry: dict[str, Any] = {"phase": p, "name": self.preset.phases[p].name, "episodes": n}
            for team in ("hunters", "prey"):
                values = returns.get(team, [])[-tail:] if n else []
                entry[f"{team}_return_last10pct"] = sum(values) / len(values) if values else None
            entry["wall_s"] = round(self._phase_wall.get(p, 0.0), 3)
            phases.append(entry)
        final_eval = {label: self.evaluate(trained) for label, trained in PAIRINGS}
        return {
            "preset": self.config.preset,
            "method": self.config.method,
            "backend": self.config.backend,
            "seed": self.config.seed,
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "wall_s": round(wall, 3),
            # the process's peak resident memory so far (a sweep runs each run in its own
            # process, so there it is the run's)
            "peak_rss_mb": peak_rss_mb(),
            "platform": platform_info(),
            # every stretch of the run, where a resume ran it on another platform
            "platforms": [dict(p) for p in self._platforms],
            "changes": [{"phase": p, "episode": e} for p, e in self.hook.fired],
            "detections": list(self.detections),
            "scheduled_changes": list(self.schedule.change_episodes),
            "phases": phases,
            "final_eval": final_eval,
        }


def platform_info() -> dict[str, Any]:
    """What sets a run's floating-point order besides its code and seed: torch and TorchRL's
    versions, the CPU and the kernels torch picked for it, and torch's thread count.

    The same seed on another CPU (or at another thread count) is another run, not a copy: a
    change of rounding re-draws the outcome (docs/performance.md).
    """
    import torchrl

    return {
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "cpu": _cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
    }


@cache
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def platform_change(before: dict[str, Any], after: dict[str, Any]) -> str:
    """What differs between two :func:`platform_info` records, as ``field: old -> new``
    (empty where nothing does)."""
    return ", ".join(
        f"{k}: {before.get(k)!r} -> {v!r}" for k, v in after.items() if before.get(k) != v
    )


def match_threads_of(last: dict[str, Any]) -> None:
    """Set torch's thread count to the one of the run's last stretch."""
    threads = last.get("torch_threads")
    if isinstance(threads, int) and threads > 0 and threads != torch.get_num_threads():
        torch.set_num_threads(threads)


def warn_of_another_platform(
    run_dir: str | os.PathLike, last: dict[str, Any], match_threads: bool
) -> None:
    """Warn where the run goes on on another platform than its last stretch's (checkpoints
    made before the stretches were kept name none: they resume unchecked)."""
    change = platform_change(last, platform_info())
    if not change:
        return
    hint = (
        ""
        if match_threads or "torch_threads" not in change
        else f"; torch.set_num_threads({last.get('torch_threads')}) first, or `ace-torchrl "
        "resume`, resumes it at its count"
    )
    warnings.warn(
        f"{str(run_dir)!r} last ran on another platform ({change}): from here its floats "
        "are not those the uninterrupted run would have computed, and a report will not "
        f"pair its seed by platform{hint}",
        stacklevel=4,
    )


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class _NoProgress:
    def update(self, n: int) -> None:
        pass

    def set_postfix(self, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, *, enabled: bool, initial: int = 0):
    if not enabled:
        return _NoProgress()
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return _NoProgress()
    return tqdm(
        total=total,
        initial=initial,
        unit="ep",
        file=sys.stderr,
        dynamic_ncols=True,
        mininterval=1.0,
    )
