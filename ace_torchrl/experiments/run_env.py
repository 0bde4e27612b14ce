"""A run's env, and what can be checked with it before a run (or a sweep) starts.

:func:`make_run_env` builds the env :class:`~ace_torchrl.experiments.runner.Run` trains in
(its preset's phases and schedule, the run's reward, ``env_options``), an option
``make_tag_env`` refuses raised as a ``ConfigError`` naming ``env_options``.
:func:`check_buffer_fits` refuses a ``buffer_size`` this machine's memory cannot hold.
:func:`check_envs` does both for a sweep's runs with one world each, before any starts.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

import torch

from ace_torchrl.experiments.config import ConfigError, TrainConfig

if TYPE_CHECKING:
    from ace_torchrl.envs.presets import Preset

__all__ = ["check_buffer_fits", "check_envs", "make_run_env", "run_preset"]


def run_preset(config: TrainConfig) -> Preset:
    """The preset a run of ``config`` plays: its own, at ``config.episodes`` where given."""
    from ace_torchrl.envs import get_preset

    preset = get_preset(config.preset)
    return preset if config.episodes is None else preset.with_episodes(config.episodes)


def make_run_env(config: TrainConfig, *, num_envs: int, seed: int) -> Any:
    """The env of a run of ``config``, with ``num_envs`` worlds seeded ``seed``."""
    from ace_torchrl.envs.presets import REWARDS

    try:
        return run_preset(config).make_env(
            config.backend,
            num_envs=num_envs,
            seed=seed,
            device=config.device,
            max_steps=config.max_steps,
            **{**REWARDS[config.reward], **config.env_options},
        )
    except ValueError as err:  # an option make_tag_env refuses
        raise ConfigError(f"env_options: {err}" if config.env_options else str(err)) from None


def _memory_bytes() -> int | None:
    """RAM plus swap, in bytes (``None`` where the OS does not say)."""
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None
    swap = 0
    with (
        contextlib.suppress(OSError, ValueError, IndexError, StopIteration),
        open("/proc/meminfo") as f,
    ):
        swap = next(int(ln.split()[1]) * 1024 for ln in f if ln.startswith("SwapTotal:"))
    return ram + swap


def check_buffer_fits(config: TrainConfig, env: Any) -> None:
    """Refuse a ``buffer_size`` whose transitions cannot fit in this machine's memory (RAM
    and swap; a CUDA device's own on a CUDA run), before anything is written: the storage
    is allocated at the first transition, and failed there with a traceback after the run
    directory was made. Each transition is priced at its observations and actions alone
    (float32, read from ``env``'s specs), about half of what the buffer stores, so no
    buffer that fits is refused."""
    where = "this machine's memory"
    memory = _memory_bytes()
    if torch.device(config.device).type == "cuda":  # the storage sits on the device
        where = f"{config.device}'s memory"
        memory = torch.cuda.get_device_properties(torch.device(config.device)).total_memory
    per_env = env.batch_size.numel()
    specs = (env.full_observation_spec, env.full_action_spec)
    floats = sum(leaf.numel() for spec in specs for leaf in spec.zero().values(True, True))
    need = config.buffer_size * (floats // per_env) * 4
    if memory is not None and need > memory:
        raise ConfigError(
            f"buffer_size={config.buffer_size} cannot fit in {where}: its "
            f"transitions need more than {need / 2**30:.1f} GiB, and it holds "
            f"{memory / 2**30:.1f} GiB"
        )


def check_envs(configs: Iterable[TrainConfig], *, memory: bool) -> None:
    """Build each distinct env of ``configs`` once, with one world, on the CPU (its specs are
    the device's; a CUDA context would stay with this process for the whole sweep): an
    ``env_options`` value that every run of it would refuse is refused here
    (``ConfigError``), before any starts; with ``memory`` (the runs train on this machine),
    a ``buffer_size`` that cannot fit too. A simulator this process cannot import (a Ray
    driver without mpe2, say) is left to the runs, which say so."""
    seen = set()
    for config in configs:
        key = (
            config.preset,
            config.backend,
            config.reward,
            config.max_steps,
            config.episodes,
            repr(sorted(config.env_options.items())),
            config.buffer_size if memory else None,
            config.device if memory else None,
        )
        if key in seen:
            continue
        seen.add(key)
        try:
            env = make_run_env(config.replace(device="cpu"), num_envs=1, seed=config.seed)
        except ImportError:
            continue
        try:
            if memory:
                check_buffer_fits(config, env)
        finally:
            env.close()
