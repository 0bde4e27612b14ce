"""Shared helpers: small seeded environments, positions read straight from the simulators."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhDelta, ValueOperator
from torchrl.objectives import DDPGLoss

from ace_torchrl.experiments import TrainConfig, get_method

# two threads, or what OMP_NUM_THREADS says: `make test` runs two suites side by side, one
# thread each, on a two-core machine
torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))


@pytest.fixture(scope="session", autouse=True)
def quick_bootstraps():
    """Fewer bootstrap replications in every test: the statistics are the same libraries'
    code (SciPy's and rliable's), the intervals coarser, the suite quicker. rliable's
    probability of improvement runs a Mann-Whitney test per replication (~5 ms each).

    Session-scoped, so that it is in place before any module-scoped fixture builds a report
    (a function-scoped patch would come after them)."""
    from ace_torchrl.metrics import aggregate

    originals = {"RESAMPLES": aggregate.RESAMPLES, "RLIABLE_RESAMPLES": aggregate.RLIABLE_RESAMPLES}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(aggregate, "RESAMPLES", 2_000)
        patch.setattr(aggregate, "RLIABLE_RESAMPLES", 25)
        yield originals  # for a test that must compute what the package computes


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


def group_ddpg_loss(env, group: str, *, cells: int = 16) -> DDPGLoss:
    """A TorchRL DDPGLoss for one group of a tag env (per-agent actors, a group critic)."""
    n, obs_dim = env.full_observation_spec[group, "observation"].shape[-2:]
    act_spec = env.full_action_spec[group, "action"]
    act_dim = act_spec.shape[-1]
    actor_net = MultiAgentMLP(
        obs_dim,
        act_dim,
        n_agents=n,
        centralized=False,
        share_params=False,
        depth=2,
        num_cells=cells,
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[(group, "observation")], out_keys=[(group, "param")]),
        in_keys=[(group, "param")],
        out_keys=[(group, "action")],
        distribution_class=TanhDelta,
        distribution_kwargs={"low": act_spec.space.low[0], "high": act_spec.space.high[0]},
        spec=act_spec,
    )
    critic_net = MultiAgentMLP(
        obs_dim + act_dim,
        1,
        n_agents=n,
        centralized=True,
        share_params=True,
        depth=2,
        num_cells=cells,
    )
    cat = TensorDictModule(
        lambda o, a: torch.cat([o, a], -1),
        in_keys=[(group, "observation"), (group, "action")],
        out_keys=[(group, "obs_action")],
    )
    value = ValueOperator(
        critic_net, in_keys=[(group, "obs_action")], out_keys=[(group, "state_action_value")]
    )
    loss = DDPGLoss(actor, TensorDictSequential(cat, value), delay_value=True, delay_actor=True)
    loss.set_keys(
        state_action_value=(group, "state_action_value"),
        reward=(group, "reward"),
        done=(group, "done"),
        terminated=(group, "terminated"),
    )
    return loss


#: A whole training run in ~2 s: 60 ablation episodes (change at 20) with 10 worlds.
TINY_RUN = dict(
    episodes=60,
    num_envs=10,
    batch_size=64,
    buffer_size=5000,
    learning_starts=300,
    num_cells=(16, 16),
    eval_episodes=8,
    eval_every=10,
)


def tiny_config(run_dir, **overrides) -> TrainConfig:
    """A ``TINY_RUN`` of ACE-D on the ablation preset (VMAS) into ``run_dir``."""
    base = dict(
        preset="ablation",
        method="ace-d",
        backend="vmas",
        **TINY_RUN,
        run_dir=str(run_dir),
        progress=False,
    )
    base.update(overrides)
    if get_method(base["method"]).adaptive_weighting:
        base.setdefault("aw_m", 10)
    return TrainConfig(**base)
