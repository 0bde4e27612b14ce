"""Dynamic ``simple_tag`` environments (VMAS and mpe2) and the backend-independent phase model.

* :mod:`~ace_torchrl.envs.phases`: :class:`Region`, :class:`Phase`, :class:`ChangeSchedule`.
* :mod:`~ace_torchrl.envs.vmas_tag`: :class:`VmasDynamicTag` (a VMAS scenario) and
  :class:`VmasTagEnv` (TorchRL's ``VmasEnv`` around it).
* :mod:`~ace_torchrl.envs.mpe_tag`: :class:`MPEDynamicTag` (an mpe2 scenario) and
  :class:`MPETagEnv` (a batch of mpe2 worlds as one TorchRL env).
* :func:`make_tag_env`: either backend from one description; :data:`PRESETS`: the paper's six
  settings.

The mpe2 backend (and with it mpe2, PettingZoo and gymnasium) is imported only when one of
its names is first used, so a VMAS-only user never imports them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from ace_torchrl.envs._common import HUNTER_GROUP, PREY_GROUP
from ace_torchrl.envs.factory import BACKENDS, make_tag_env
from ace_torchrl.envs.phases import ARENA_BOUND, GROUPS, ChangeSchedule, Phase, Region
from ace_torchrl.envs.presets import PRESETS, Preset, get_preset, plot_phases
from ace_torchrl.envs.vmas_tag import MPEPhysicsWorld, VmasDynamicTag, VmasTagEnv

__all__ = [
    "ARENA_BOUND",
    "BACKENDS",
    "GROUPS",
    "HUNTER_GROUP",
    "PRESETS",
    "PREY_GROUP",
    "ChangeSchedule",
    "MPEDynamicTag",
    "MPEPhysicsWorld",
    "MPETagEnv",
    "Phase",
    "Preset",
    "Region",
    "VmasDynamicTag",
    "VmasTagEnv",
    "get_preset",
    "make_tag_env",
    "plot_phases",
]

if TYPE_CHECKING:
    from ace_torchrl.envs.mpe_tag import MPEDynamicTag, MPETagEnv

_LAZY = {"MPEDynamicTag": "ace_torchrl.envs.mpe_tag", "MPETagEnv": "ace_torchrl.envs.mpe_tag"}


def __getattr__(name: str) -> Any:
    """Import the mpe2 backend on first use of one of its names (PEP 562)."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
