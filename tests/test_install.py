"""The installed set is the lock `make` installed, and the torch/torchrl pair is a supported one.

`make test` runs the fast suite twice: in `.venv` at constraints/high.txt (today's torchrl)
and in `.venv-low` at constraints/low.txt (the oldest supported torchrl, with BenchMARL).
It names the lock in ``ACE_TORCHRL_LOCK``; without it, these tests find the lock whose
torchrl matches the installed one.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import re
from pathlib import Path

import pytest
import torch
from packaging.specifiers import SpecifierSet
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer

from ace_torchrl import compat

ROOT = Path(__file__).resolve().parents[1]
LOCKS = sorted((ROOT / "constraints").glob("*.txt"))


def _read_lock(path: Path) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, version = line.split("==")
            pins[re.sub(r"[-_.]+", "-", name).lower()] = version
    return pins


def _lock_in_use() -> Path:
    named = os.environ.get("ACE_TORCHRL_LOCK")
    if named:
        return ROOT / named
    torchrl = md.version("torchrl")
    for path in LOCKS:
        if _read_lock(path).get("torchrl") == torchrl:
            return path
    pytest.fail(f"no lock in constraints/ pins the installed torchrl {torchrl}")


def test_the_two_locks_are_the_two_ends_of_the_range():
    pins = {p.stem: _read_lock(p) for p in LOCKS}
    assert set(pins) == {"high", "low"}
    assert compat._release(pins["low"]["torchrl"]) == (0, 11, 0)
    assert compat._release(pins["high"]["torchrl"])[:2] == (0, 15)
    assert pins["low"]["benchmarl"] == "1.5.2"  # BenchMARL's newest, beside the oldest torchrl
    for lock in pins.values():  # tensordict moves in lockstep with torchrl
        assert compat._release(lock["tensordict"])[:2] == compat._release(lock["torchrl"])[:2]
        # public versions only: PyPI serves no local ones (torch's +cpu), so a fresh machine
        # could not install the lock
        assert not {name: v for name, v in lock.items() if "+" in v}


def test_the_locks_share_every_pin_but_torch_torchrl_and_tensordict():
    """`make test` runs the report's statistics tests only once, in test-low (see the
    Makefile's HIGH_RUN_ONCE): that holds while numpy, SciPy, rliable, lifelines, matplotlib and
    everything else both locks pin are pinned alike."""
    high, low = (_read_lock(ROOT / "constraints" / f"{end}.txt") for end in ("high", "low"))
    differ = {name for name in high.keys() & low.keys() if high[name] != low[name]}
    assert differ == {"torch", "torchrl", "tensordict"}
    for name in ("numpy", "scipy", "rliable", "lifelines", "matplotlib"):
        assert name in high and name in low, name


def test_installed_versions_are_the_locks():
    lock = _read_lock(_lock_in_use())
    wrong = {}
    for name, version in lock.items():
        try:
            installed = md.version(name)
        except md.PackageNotFoundError:
            installed = None
        # PEP 440 matching: the lock's public torch==2.13.0 is the installed 2.13.0+cpu
        if installed is None or not SpecifierSet(f"=={version}").contains(installed):
            wrong[name] = (version, installed)
    assert not wrong, f"(locked, installed) differ; rebuild the venv with `make`: {wrong}"


def test_extension_loads_where_torchrl_was_built_for_this_torch():
    """torchrl >= 0.14 with torch 2.14 loads its C++ extension; 0.11-0.13 need an older torch."""
    pair = compat.TORCHRL_VERSION[:2], compat._release(torch.__version__)[:2]
    if pair[0] >= (0, 14) and pair[1] == (2, 14):
        assert compat.HAS_TORCHRL_EXTENSION
    elif pair[0] <= (0, 13):
        assert not compat.HAS_TORCHRL_EXTENSION  # if this fails, the note in compat is stale


@pytest.mark.skipif(not compat.HAS_TORCHRL_EXTENSION, reason="torchrl's C++ extension absent")
def test_prioritized_sampler_constructs_and_samples():
    sampler = PrioritizedSampler(max_capacity=64, alpha=0.6, beta=0.4)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), sampler=sampler, batch_size=8)
    rb.extend(TensorDict({"x": torch.arange(32.0)}, batch_size=[32]))
    rb.update_priority(torch.arange(32), torch.linspace(0.1, 10.0, 32))
    batch = rb.sample()
    assert batch["x"].shape == (8,)
    assert "priority_weight" in batch.keys()
