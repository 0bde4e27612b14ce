"""Shared helpers: small seeded environments, positions read straight from the simulators."""

from __future__ import annotations

import numpy as np
import pytest
import torch

torch.set_num_threads(2)


def vmas_positions(env) -> dict[str, torch.Tensor]:
    """``{"hunters": [B, n, 2], "prey": ..., "obstacles": ...}`` from a VmasTagEnv's world."""
    world = env._env.world
    hunters = [a.state.pos for a in world.agents if a.adversary]
    prey = [a.state.pos for a in world.agents if not a.adversary]
    marks = [m.state.pos for m in world.landmarks]
    return {
        "hunters": torch.stack(hunters, 1).clone(),
        "prey": torch.stack(prey, 1).clone(),
        "obstacles": torch.stack(marks, 1).clone(),
    }


def mpe_positions(env) -> dict[str, torch.Tensor]:
    """The same for an MPETagEnv (mpe2 worlds hold float64 numpy arrays)."""

    def grab(select):
        return torch.tensor(np.array([[e.state.p_pos for e in select(w)] for w in env.worlds]))

    return {
        "hunters": grab(lambda w: [a for a in w.agents if a.adversary]),
        "prey": grab(lambda w: [a for a in w.agents if not a.adversary]),
        "obstacles": grab(lambda w: list(w.landmarks)),
    }


def positions(env) -> dict[str, torch.Tensor]:
    return vmas_positions(env) if hasattr(env, "_env") else mpe_positions(env)


def inside(pos: torch.Tensor, region) -> torch.Tensor:
    low = torch.tensor(region.low, dtype=pos.dtype)
    high = torch.tensor(region.high, dtype=pos.dtype)
    return ((pos >= low) & (pos <= high)).all(-1)


@pytest.fixture(params=["vmas", "mpe"])
def backend(request) -> str:
    return request.param
