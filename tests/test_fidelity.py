"""VMAS with ``mpe_faithful=True`` against mpe2, from the same start with the same actions.

Tolerances (documented in the README's "VMAS vs mpe2"): over a full 25-step episode the
positions stay within ``POS_TOL`` and the rewards within ``REW_TOL`` of mpe2's. What remains
is float32 (VMAS) against float64 (mpe2) rounding; measured ~3e-6 and ~1e-5 over 30 seeds.
Stock VMAS (``mpe_faithful=False``) drifts by tenths of the arena in the same test.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ace_torchrl.envs import MPETagEnv, VmasTagEnv
from ace_torchrl.envs.presets import REWARDS

POS_TOL = 1e-4
REW_TOL = 1e-3
SEEDS = range(8)


def episode_divergence(
    seed: int, mpe_faithful: bool, reward: str = "sparse"
) -> tuple[float, float]:
    options = REWARDS[reward]  # the same scenario options on both backends
    mpe = MPETagEnv(num_envs=1, seed=seed, **options)
    vmas = VmasTagEnv(num_envs=1, seed=seed, mpe_faithful=mpe_faithful, **options)
    td_m, td_v = mpe.reset(), vmas.reset()
    # Same start: copy mpe2's initial state into the VMAS world.
    world_m = mpe.worlds[0]
    world_v = vmas._env.world
    pairs = list(
        zip(world_v.agents + world_v.landmarks, world_m.agents + world_m.landmarks, strict=True)
    )
    for ent_v, ent_m in pairs:
        ent_v.set_pos(torch.tensor(ent_m.state.p_pos, dtype=torch.float32)[None], batch_index=None)
        ent_v.set_vel(torch.zeros(1, 2), batch_index=None)
    rng = np.random.default_rng(seed)
    max_pos = max_rew = 0.0
    for _ in range(25):
        a = torch.tensor(rng.random((1, 6, 5)), dtype=torch.float32)  # mpe2's 5-D action
        u = torch.stack([a[..., 2] - a[..., 1], a[..., 4] - a[..., 3]], dim=-1)  # its force
        td_m["adversary", "action"], td_m["agent", "action"] = a[:, :3], a[:, 3:]
        td_v["adversary", "action"], td_v["agent", "action"] = u[:, :3], u[:, 3:]
        td_m, td_v = mpe.step(td_m)["next"], vmas.step(td_v)["next"]
        pos_m = torch.tensor(np.array([e.state.p_pos for _, e in pairs[:6]]))
        pos_v = torch.stack([e.state.pos[0] for e, _ in pairs[:6]]).double()
        max_pos = max(max_pos, (pos_m - pos_v).abs().max().item())
        for g in ("adversary", "agent"):
            max_rew = max(max_rew, (td_m[g, "reward"] - td_v[g, "reward"]).abs().max().item())
    return max_pos, max_rew


@pytest.mark.parametrize("reward", ["sparse", "shaped"])
@pytest.mark.parametrize("seed", SEEDS)
def test_mpe_faithful_vmas_tracks_mpe2_for_an_episode(seed, reward):
    """Positions and both teams' rewards, with the capture rewards alone and with MPE's
    distance shaping for hunters and prey (the paper's reward, the presets' default)."""
    max_pos, max_rew = episode_divergence(seed, mpe_faithful=True, reward=reward)
    assert max_pos < POS_TOL, max_pos
    assert max_rew < REW_TOL, max_rew


def test_the_shaping_is_really_on():
    """The shaped rewards differ from the sparse ones on the same episode (else the test
    above would compare the sparse rewards twice)."""
    rewards = {}
    for reward in ("sparse", "shaped"):
        env = VmasTagEnv(num_envs=4, seed=0, mpe_faithful=True, **REWARDS[reward])
        torch.manual_seed(0)
        rewards[reward] = env.rollout(5)["next", "adversary", "reward"]
    assert not torch.allclose(rewards["sparse"], rewards["shaped"])
    assert (rewards["shaped"] < 0).any()  # the hunters' distance penalty


def test_stock_vmas_does_not():
    drift = [episode_divergence(seed, mpe_faithful=False)[0] for seed in SEEDS]
    assert max(drift) > 100 * POS_TOL, drift
