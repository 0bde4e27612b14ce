"""``key=value`` overrides (the CLI's and a sweep's), typed by :class:`TrainConfig`'s fields."""

from __future__ import annotations

import json
import types
import typing
from collections.abc import Sequence
from typing import Any

from ace_torchrl.experiments.config import ConfigError, TrainConfig, check_keys

__all__ = ["parse_overrides"]


def _field_type(name: str) -> Any:
    hints = typing.get_type_hints(TrainConfig)
    return hints[name]


def _coerce(name: str, text: str) -> Any:
    """Parse ``text`` into the type of field ``name``."""
    tp = _field_type(name)
    base, optional = tp, False
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(members) < len(typing.get_args(tp))
        base = members[0]
    if optional and text.lower() in ("none", "null"):
        return None
    origin = typing.get_origin(base)
    try:
        if base is bool:
            if text.lower() in ("true", "1", "yes", "on"):
                return True
            if text.lower() in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if base is int:
            return int(text.replace("_", ""))
        if base is float:
            return float(text)
        if base is str:
            return text
        if origin is tuple or base is tuple:
            return tuple(int(v) for v in text.strip("()[] ").split(",") if v.strip())
        if origin is dict or base is dict:
            return json.loads(text)
    except (ValueError, json.JSONDecodeError):
        pass
    raise ConfigError(f"{name}={text!r}: expected {_describe(tp)}")


def _describe(tp: Any) -> str:
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        return " or ".join(_describe(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "None"
    if typing.get_origin(tp) is tuple:
        return "a comma-separated list of ints"
    return getattr(tp, "__name__", str(tp))


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["lr_actor=0.001", "num_cells=128,128"]`` -> typed values, unknown keys refused.

    Examples:
        >>> parse_overrides(["lr_actor=1e-3", "num_cells=128,128", "aw_max_episodes=none"])
        {'lr_actor': 0.001, 'num_cells': (128, 128), 'aw_max_episodes': None}
    """
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value")
        key, text = item.split("=", 1)
        key = key.strip().replace("-", "_")
        check_keys({key: None})
        if key in out:  # a second value would silently win over the first, never checked
            raise ConfigError(f"override {key!r} is given twice ({items!r}): give it once")
        out[key] = _coerce(key, text.strip())
    return out
