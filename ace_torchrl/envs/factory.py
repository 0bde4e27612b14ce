"""One entry point that builds either backend from the same description."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import torch
from torchrl.envs import EnvBase

from ace_torchrl.envs._common import VMAS_TAG_FLAGS, check_bool, check_int
from ace_torchrl.envs.phases import ChangeSchedule, Phase, check_phases

__all__ = ["BACKENDS", "make_tag_env"]

#: The simulators :func:`make_tag_env` can build.
BACKENDS: tuple[str, ...] = ("vmas", "mpe")

_VMAS_OPTIONS = VMAS_TAG_FLAGS | {"prey_boundary_penalty", "continuous_actions"}
_MPE_OPTIONS = frozenset({"shape_agent_rew", "shape_adversary_rew", "vectorized"})
_COUNTS = frozenset({"num_hunters", "num_prey", "num_obstacles", "mpe_faithful"})
#: Per backend, the keyword options of :func:`make_tag_env` a run's ``env_options`` may set
#: (the run passes ``num_envs``, ``seed``, ``device`` and ``max_steps`` itself).
ENV_OPTIONS: dict[str, frozenset[str]] = {
    "vmas": _VMAS_OPTIONS | _COUNTS,
    "mpe": _MPE_OPTIONS | _COUNTS,
}


def _check_device(device: str | torch.device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} was asked for but CUDA is not available; use 'cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(
            f"device={device!r} was asked for but this machine has "
            f"{torch.cuda.device_count()} CUDA device(s)"
        )
    return dev


def make_tag_env(
    backend: Literal["vmas", "mpe"] = "vmas",
    *,
    num_envs: int = 1,
    phases: Sequence[Phase] | Phase | None = None,
    schedule: ChangeSchedule | None = None,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    num_hunters: int = 3,
    num_prey: int = 3,
    num_obstacles: int = 2,
    max_steps: int = 25,
    mpe_faithful: bool | None = None,
    **scenario_options: Any,
) -> EnvBase:
    """Build a dynamic ``simple_tag`` environment on VMAS or mpe2, ready for multi-agent losses.

    Every argument is checked before anything is built. The environment carries per-group
    episode returns (``(group, "episode_reward")``) and done flags expanded to each group
    (``(group, "done")``, ``(group, "terminated")``) as TorchRL's multi-agent ``DDPGLoss``
    needs; see :mod:`ace_torchrl.envs._common` for every key.

    Args:
        backend: ``"vmas"`` (vectorised, the fast default) or ``"mpe"`` (mpe2, exact).

    Keyword Args:
        num_envs: parallel worlds (>= 1).
        phases: the phases; default one whole-map phase (or one per schedule phase).
        schedule: when the phase changes; it must have as many phases as ``phases``. It is
            kept on the env as ``env.schedule`` for the trainer hook; the env itself only
            changes phase through ``env.set_phase``.
        seed: seeds the simulator and the spawns.
        device: ``"cpu"`` (default) or ``"cuda"``.
        num_hunters, num_prey, num_obstacles: entity counts (3, 3, 2, the paper's).
        max_steps: episode length (25).
        mpe_faithful: VMAS only: mpe2's physics and rewards; default True (the paper ran
            MPE). On ``"mpe"`` it can only be True or None.
        **scenario_options: reward-shaping and observation flags. VMAS:
            ``shape_agent_rew``, ``shape_adversary_rew``, ``agents_share_rew``,
            ``adversaries_share_rew``, ``observe_same_team``, ``observe_pos``,
            ``observe_vel``, ``respawn_at_catch``, ``prey_boundary_penalty``,
            ``continuous_actions``; mpe2: ``shape_agent_rew``, ``shape_adversary_rew``,
            ``vectorized`` (default True: every world stepped at once, bitwise mpe2's results;
            False: mpe2's ``World`` objects stepped one by one).

    Returns:
        A :class:`~ace_torchrl.envs.VmasTagEnv` or :class:`~ace_torchrl.envs.MPETagEnv` with
        ``set_phase``, ``phase``, ``active_phases`` and ``schedule``.

    Raises:
        ValueError: an unknown backend or option, ``num_envs < 1``, phases that do not match
            the schedule or the entity counts, an unavailable device.

    Examples:
        >>> from ace_torchrl.envs import ChangeSchedule, Phase, Region, make_tag_env
        >>> phases = [Phase(prey=Region((-1.0, -1.0), (-0.5, -0.5))), Phase()]
        >>> schedule = ChangeSchedule(num_episodes=100, change_episodes=(40,))
        >>> env = make_tag_env("vmas", num_envs=16, phases=phases, schedule=schedule, seed=0)
        >>> env.schedule.phase_at(40)
        1
        >>> td = env.rollout(3)
        >>> td["next", "adversary", "done"].shape
        torch.Size([16, 3, 3, 1])
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {backend!r}")
    check_int(num_envs, "num_envs", minimum=1)
    check_int(max_steps, "max_steps", minimum=1)
    check_int(num_hunters, "num_hunters", minimum=1)
    check_int(num_prey, "num_prey", minimum=1)
    check_int(num_obstacles, "num_obstacles", minimum=0)
    if seed is not None:
        check_int(seed, "seed", minimum=0)
        if backend == "vmas" and seed >= 2**32:  # VMAS seeds numpy's legacy generator with it
            raise ValueError(f"seed must be below 2**32 on the vmas backend, got {seed!r}")
    if schedule is not None and not isinstance(schedule, ChangeSchedule):
        raise ValueError(
            f"schedule must be a ChangeSchedule or None, got {type(schedule).__name__}"
        )
    if phases is None:
        phases = tuple(Phase() for _ in range(schedule.num_phases if schedule else 1))
    phases = check_phases(
        phases, num_hunters=num_hunters, num_prey=num_prey, num_obstacles=num_obstacles
    )
    if schedule is not None and schedule.num_phases != len(phases):
        raise ValueError(
            f"schedule has {schedule.num_phases} phase(s) (changes at "
            f"{list(schedule.change_episodes)}) but phases has {len(phases)}: they must match"
        )
    allowed = _VMAS_OPTIONS if backend == "vmas" else _MPE_OPTIONS
    unknown = sorted(set(scenario_options) - allowed)
    if unknown:
        raise ValueError(
            f"unknown scenario option(s) {unknown} for backend {backend!r}; allowed: {sorted(allowed)}"
        )
    for name, value in sorted(scenario_options.items()):  # every option is a flag
        check_bool(value, name)
    if mpe_faithful is not None and not isinstance(mpe_faithful, bool):
        raise ValueError(f"mpe_faithful must be a bool or None, got {mpe_faithful!r}")
    if backend == "mpe" and mpe_faithful is False:
        raise ValueError("mpe_faithful=False is a VMAS option; the 'mpe' backend is mpe2 itself")
    dev = _check_device(device)

    common = dict(
        num_envs=num_envs,
        num_hunters=num_hunters,
        num_prey=num_prey,
        num_obstacles=num_obstacles,
        max_steps=max_steps,
        seed=seed,
        device=dev,
    )
    if backend == "vmas":
        from ace_torchrl.envs.vmas_tag import VmasTagEnv

        env = VmasTagEnv(
            phases,
            mpe_faithful=True if mpe_faithful is None else mpe_faithful,
            **common,
            **scenario_options,
        )
    else:
        from ace_torchrl.envs.mpe_tag import MPETagEnv

        env = MPETagEnv(phases, **common, **scenario_options)
    env.schedule = schedule
    return env
