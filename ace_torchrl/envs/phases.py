"""The dynamic-environment model, independent of any simulator.

A *dynamic environment* (the paper's section 2.1) is a sequence of tasks that share their
observation and action spaces. For ``simple_tag`` a task is a :class:`Phase`: where each
entity group spawns, and optionally a bunker that hides agents. A :class:`ChangeSchedule`
says at which episodes the phase changes. Both backends (:mod:`ace_torchrl.envs.vmas_tag`
and :mod:`ace_torchrl.envs.mpe_tag`) read the same objects.

Coordinates are those of ``simple_tag``: the arena is the square ``[-1, 1]^2`` (agents
spawn anywhere in it, obstacles in ``[-0.9, 0.9]^2``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from numbers import Integral
from typing import Any

__all__ = [
    "ARENA_BOUND",
    "GROUPS",
    "ChangeSchedule",
    "Phase",
    "Region",
]

#: Half-width of the ``simple_tag`` arena: entities spawn inside ``[-ARENA_BOUND, ARENA_BOUND]^2``.
ARENA_BOUND: float = 1.0

#: The entity groups a phase places, in the order used everywhere (hunters are TorchRL's
#: ``"adversary"`` group, prey its ``"agent"`` group).
GROUPS: tuple[str, ...] = ("hunters", "prey", "obstacles")


def _pair(value: Any, name: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair of numbers (x, y), got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x, y


@dataclass(frozen=True)
class Region:
    """An axis-aligned box of the arena, ``low <= (x, y) <= high``.

    Args:
        low: the lower-left corner ``(x, y)``.
        high: the upper-right corner ``(x, y)``; strictly above ``low`` on both axes.
        name: an optional label used in plots and logs.

    Raises:
        ValueError: a corner is not a finite pair, ``low >= high`` on an axis, or the box
            leaves the arena ``[-ARENA_BOUND, ARENA_BOUND]^2``.

    Examples:
        >>> box = Region(low=(-1.0, -1.0), high=(-0.5, -0.5), name="lower-left")
        >>> box.contains(-0.7, -0.9)
        True
        >>> Region.from_dict(box.to_dict()) == box
        True
        >>> Region.whole_map().low
        (-1.0, -1.0)
    """

    low: tuple[float, float]
    high: tuple[float, float]
    name: str = ""

    def __post_init__(self) -> None:
        low = _pair(self.low, "Region.low")
        high = _pair(self.high, "Region.high")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        for axis, lo, hi in (("x", low[0], high[0]), ("y", low[1], high[1])):
            if not lo < hi:
                raise ValueError(
                    f"Region {self.name or ''!s}: low must be < high on every axis; on {axis} "
                    f"got low={lo} >= high={hi}"
                )
            if lo < -ARENA_BOUND or hi > ARENA_BOUND:
                raise ValueError(
                    f"Region {self.name or ''!s}: must lie inside the arena "
                    f"[-{ARENA_BOUND}, {ARENA_BOUND}] on every axis; on {axis} got [{lo}, {hi}]"
                )

    @classmethod
    def whole_map(cls) -> Region:
        """The whole arena: where ``simple_tag`` spawns its agents."""
        return cls((-ARENA_BOUND, -ARENA_BOUND), (ARENA_BOUND, ARENA_BOUND), "whole map")

    @classmethod
    def obstacle_default(cls) -> Region:
        """``[-0.9, 0.9]^2``: where ``simple_tag`` spawns its obstacles (landmarks)."""
        b = ARENA_BOUND - 0.1
        return cls((-b, -b), (b, b), "whole map")

    def contains(self, x: float, y: float) -> bool:
        """Whether the point ``(x, y)`` lies in the box (borders included)."""
        return self.low[0] <= x <= self.high[0] and self.low[1] <= y <= self.high[1]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(x_low, y_low, x_high, y_high)``."""
        return (*self.low, *self.high)

    def to_dict(self) -> dict[str, Any]:
        """A plain, JSON-friendly dict."""
        return {"low": list(self.low), "high": list(self.high), "name": self.name}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Region:
        """Inverse of :meth:`to_dict`."""
        return cls(tuple(data["low"]), tuple(data["high"]), str(data.get("name", "")))


def _region(value: Region | Mapping[str, Any] | None, default: Region, name: str) -> Region:
    if value is None:
        return default
    if isinstance(value, Region):
        return value
    if isinstance(value, Mapping):
        return Region.from_dict(value)
    raise ValueError(f"{name} must be a Region, a dict or None, got {type(value).__name__}")


def _count(value: Any, name: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be a non-negative int or None, got {value!r}")
    return value


@dataclass(frozen=True)
class Phase:
    """One task of a dynamic environment: a spawn region per group and an optional bunker.

    The observation and action spaces never change between phases, so a phase cannot change
    how many entities there are; it may *state* the counts it was designed for
    (``num_hunters`` and so on), and every phase of one environment must then agree with
    the environment's counts.

    Args:
        hunters: where the hunters (TorchRL group ``"adversary"``) spawn;
            default the whole map.
        prey: where the prey (TorchRL group ``"agent"``) spawn; default the whole map.
        obstacles: where the obstacles spawn; default ``[-0.9, 0.9]^2`` as in ``simple_tag``.
        bunker: while an agent's centre is inside this box, the other agents' observations of
            it (relative position and velocity) are zero. ``None``: no bunker.
        name: a label for logs and plots.
        num_hunters, num_prey, num_obstacles: optional counts this phase expects.

    Examples:
        >>> before = Phase(prey=Region((-1.0, -1.0), (-0.5, -0.5)), name="prey boxed")
        >>> after = Phase(name="all random")
        >>> before.prey.high, after.prey.high
        ((-0.5, -0.5), (1.0, 1.0))
        >>> Phase.from_dict(before.to_dict()) == before
        True
    """

    hunters: Region = field(default_factory=Region.whole_map)
    prey: Region = field(default_factory=Region.whole_map)
    obstacles: Region = field(default_factory=Region.obstacle_default)
    bunker: Region | None = None
    name: str = ""
    num_hunters: int | None = None
    num_prey: int | None = None
    num_obstacles: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "hunters", _region(self.hunters, Region.whole_map(), "hunters"))
        object.__setattr__(self, "prey", _region(self.prey, Region.whole_map(), "prey"))
        object.__setattr__(
            self, "obstacles", _region(self.obstacles, Region.obstacle_default(), "obstacles")
        )
        if self.bunker is not None:
            object.__setattr__(self, "bunker", _region(self.bunker, Region.whole_map(), "bunker"))
        for name in ("num_hunters", "num_prey", "num_obstacles"):
            object.__setattr__(self, name, _count(getattr(self, name), name))

    def region(self, group: str) -> Region:
        """The spawn region of ``group`` (one of :data:`GROUPS`)."""
        if group not in GROUPS:
            raise ValueError(f"group must be one of {GROUPS}, got {group!r}")
        return getattr(self, group)

    def to_dict(self) -> dict[str, Any]:
        """A plain, JSON-friendly dict."""
        return {
            "name": self.name,
            "hunters": self.hunters.to_dict(),
            "prey": self.prey.to_dict(),
            "obstacles": self.obstacles.to_dict(),
            "bunker": None if self.bunker is None else self.bunker.to_dict(),
            "num_hunters": self.num_hunters,
            "num_prey": self.num_prey,
            "num_obstacles": self.num_obstacles,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Phase:
        """Inverse of :meth:`to_dict`."""
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ValueError(
                f"Phase.from_dict: unknown keys {sorted(unknown)}; allowed {sorted(known)}"
            )
        return cls(**dict(data))


def check_phases(
    phases: Sequence[Phase],
    *,
    num_hunters: int,
    num_prey: int,
    num_obstacles: int,
) -> tuple[Phase, ...]:
    """Validate a phase list against an environment's entity counts.

    Returns the phases as a tuple. Raises ``ValueError`` naming the offending phase when the
    list is empty, holds something that is not a :class:`Phase`, or a phase states an entity
    count that differs from the environment's (the spaces would change).
    """
    if isinstance(phases, Phase):
        phases = (phases,)
    phases = tuple(phases)
    if not phases:
        raise ValueError("phases must hold at least one Phase, got an empty sequence")
    counts = {"num_hunters": num_hunters, "num_prey": num_prey, "num_obstacles": num_obstacles}
    for i, phase in enumerate(phases):
        if not isinstance(phase, Phase):
            raise ValueError(f"phases[{i}] must be a Phase, got {type(phase).__name__}")
        for key, expected in counts.items():
            stated = getattr(phase, key)
            if stated is not None and stated != expected:
                raise ValueError(
                    f"phases[{i}].{key}={stated} differs from the environment's {key}={expected}: "
                    "entity counts must be the same in every phase (the observation and action "
                    "spaces cannot change)"
                )
    return phases


@dataclass(frozen=True)
class ChangeSchedule:
    """The episodes at which a dynamic environment moves to its next phase.

    Episode ``e`` (0-based, counted over all sub-environments) is played in phase
    ``sum(c <= e for c in change_episodes)``: with ``change_episodes=(10_000,)`` episodes
    0..9,999 use phase 0 and episode 10,000 on uses phase 1.

    Args:
        num_episodes: length of the run in episodes (>= 1).
        change_episodes: strictly increasing episodes in ``(0, num_episodes)``.

    Examples:
        >>> s = ChangeSchedule(num_episodes=30_000, change_episodes=(10_000,))
        >>> s.num_phases, s.phase_at(9_999), s.phase_at(10_000)
        (2, 0, 1)
        >>> s.scaled(300).change_episodes
        (100,)
        >>> ChangeSchedule.from_dict(s.to_dict()) == s
        True
    """

    num_episodes: int
    change_episodes: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.num_episodes, bool) or not isinstance(self.num_episodes, int):
            raise ValueError(f"num_episodes must be an int >= 1, got {self.num_episodes!r}")
        if self.num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {self.num_episodes}")
        if isinstance(self.change_episodes, (str, bytes, AbstractSet)) or not isinstance(
            self.change_episodes, Iterable
        ):  # a set's order is its hashing's, not the changes'
            raise ValueError(
                f"change_episodes must be a sequence of ints, got {self.change_episodes!r}"
            )
        changes = tuple(self.change_episodes)
        for i, c in enumerate(changes):
            if isinstance(c, bool) or not isinstance(c, int):
                raise ValueError(f"change_episodes[{i}] must be an int, got {c!r}")
            if not 0 < c < self.num_episodes:
                raise ValueError(
                    f"change_episodes[{i}]={c} is outside the run: every change must be in "
                    f"(0, num_episodes={self.num_episodes})"
                )
            if i and c <= changes[i - 1]:
                raise ValueError(
                    f"change_episodes must be strictly increasing, got {list(changes)} "
                    f"({changes[i - 1]} then {c})"
                )
        object.__setattr__(self, "change_episodes", changes)

    @property
    def num_phases(self) -> int:
        """How many phases the schedule walks through."""
        return len(self.change_episodes) + 1

    def phase_at(self, episode: int) -> int:
        """The phase index in which (0-based) ``episode`` is played."""
        if isinstance(episode, bool) or not isinstance(episode, Integral) or episode < 0:
            raise ValueError(f"episode must be an int >= 0, got {episode!r}")
        return sum(c <= episode for c in self.change_episodes)

    def scaled(self, num_episodes: int) -> ChangeSchedule:
        """The same schedule stretched to ``num_episodes``, change points scaled proportionally.

        Change points are rounded and kept strictly increasing inside the run; a run too short
        to hold them all raises ``ValueError``.
        """
        if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or num_episodes < 1:
            raise ValueError(f"num_episodes must be an int >= 1, got {num_episodes!r}")
        if num_episodes <= len(self.change_episodes):
            raise ValueError(
                f"num_episodes={num_episodes} is too short for {len(self.change_episodes)} "
                f"change(s): need at least {len(self.change_episodes) + 1} episodes"
            )
        out: list[int] = []
        for c in self.change_episodes:
            v = max(1, round(c * num_episodes / self.num_episodes))
            if out and v <= out[-1]:
                v = out[-1] + 1
            out.append(v)
        # Push back from the end so every change stays strictly inside the run.
        for i in range(len(out) - 1, -1, -1):
            limit = num_episodes - (len(out) - i)
            out[i] = min(out[i], limit)
        return ChangeSchedule(num_episodes, tuple(out))

    def to_dict(self) -> dict[str, Any]:
        """A plain, JSON-friendly dict."""
        return {"num_episodes": self.num_episodes, "change_episodes": list(self.change_episodes)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ChangeSchedule:
        """Inverse of :meth:`to_dict`."""
        unknown = set(data) - {"num_episodes", "change_episodes"}
        if unknown:
            raise ValueError(
                f"ChangeSchedule.from_dict: unknown keys {sorted(unknown)}; "
                "allowed ['change_episodes', 'num_episodes']"
            )
        # unconverted: the constructor refuses what it refuses (30000.5 is not truncated)
        return cls(data["num_episodes"], tuple(data.get("change_episodes", ())))
