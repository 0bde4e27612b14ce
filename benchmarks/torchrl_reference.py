"""A reference MADDPG written the way TorchRL's competitive multi-agent DDPG tutorial does it.

Following ``tutorials/sphinx-tutorials/multiagent_competitive_ddpg.py`` (TorchRL): per group a
``ProbabilisticActor`` over a ``MultiAgentMLP`` with a ``TanhDelta``, a ``DDPGLoss``, a
``SoftUpdate``, two Adam optimisers, ``AdditiveGaussianModule`` exploration, one
``TensorDictReplayBuffer`` over the full collected tensordicts, a ``Collector``. As in
MADDPG (and as :mod:`ace_torchrl`), each agent's critic reads every agent's observation and
action, actors and critics have targets, and the target value uses every group's *target*
actor for the next actions (computed before each group's loss, as TorchRL's multi-group
recipe requires). Networks, batch size, learning rates, gamma, tau and the update schedule
are the same as ours; nothing is handicapped.
"""

from __future__ import annotations

import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP, ProbabilisticActor, TanhDelta
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators


class GlobalQ(torch.nn.Module):
    """Each agent of one group: an MLP over all agents' observations and actions."""

    def __init__(self, in_features: int, n_agents: int, num_cells: int, depth: int) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.mlp = MultiAgentMLP(
            n_agent_inputs=in_features,
            n_agent_outputs=1,
            n_agents=n_agents,
            centralized=False,
            share_params=False,
            depth=depth,
            num_cells=num_cells,
            activation_class=torch.nn.ReLU,
        )

    def forward(self, *obs_and_actions: torch.Tensor) -> torch.Tensor:
        flat = torch.cat([x.flatten(-2) for x in obs_and_actions], dim=-1)  # [B, all inputs]
        return self.mlp(flat.unsqueeze(-2).expand(*flat.shape[:-1], self.n_agents, flat.shape[-1]))


class ReferenceMADDPG:
    """Per-group TorchRL DDPG pieces with cross-group critics (see the module docstring)."""

    def __init__(
        self,
        env,
        *,
        num_cells: int = 64,
        depth: int = 2,
        lr: float = 1e-2,
        gamma: float = 0.95,
        tau: float = 0.01,
        batch_size: int = 1024,
        buffer_size: int = 1_000_000,
        max_grad_norm: float = 0.5,
    ) -> None:
        self.env = env
        self.groups = list(env.full_action_spec.keys())
        self.max_grad_norm = max_grad_norm
        spec_keys = []
        in_features = 0
        for g in self.groups:
            spec_keys += [(g, "observation"), (g, "action")]
            n, d = env.full_observation_spec[g, "observation"].shape[-2:]
            in_features += n * (d + env.full_action_spec[g, "action"].shape[-1])
        self.actors, self.losses, self.updaters, self.opts, noise = {}, {}, {}, {}, []
        for g in self.groups:
            n, d = env.full_observation_spec[g, "observation"].shape[-2:]
            spec = env.full_action_spec[g, "action"]
            a = spec.shape[-1]
            net = MultiAgentMLP(
                n_agent_inputs=d,
                n_agent_outputs=a,
                n_agents=n,
                centralized=False,
                share_params=False,
                depth=depth,
                num_cells=num_cells,
                activation_class=torch.nn.ReLU,
            )
            actor = ProbabilisticActor(
                TensorDictModule(net, in_keys=[(g, "observation")], out_keys=[(g, "param")]),
                in_keys=[(g, "param")],
                out_keys=[(g, "action")],
                distribution_class=TanhDelta,
                distribution_kwargs={"low": spec.space.low[0], "high": spec.space.high[0]},
                spec=spec,
                return_log_prob=False,
            )
            critic = TensorDictModule(
                GlobalQ(in_features, n, num_cells, depth),
                in_keys=spec_keys,
                out_keys=[(g, "state_action_value")],
            )
            loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
            loss.set_keys(
                state_action_value=(g, "state_action_value"),
                reward=(g, "reward"),
                done=(g, "done"),
                terminated=(g, "terminated"),
            )
            loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
            self.actors[g] = actor
            self.losses[g] = loss
            self.updaters[g] = SoftUpdate(loss, tau=tau)
            self.opts[g] = {
                "actor": torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=lr),
                "critic": torch.optim.Adam(
                    loss.value_network_params.flatten_keys().values(), lr=lr
                ),
            }
            noise.append(
                AdditiveGaussianModule(
                    spec=spec,
                    sigma_init=0.9,
                    sigma_end=0.1,
                    annealing_num_steps=10**6,
                    action_key=(g, "action"),
                )
            )
        self.policy = TensorDictSequential(*self.actors.values(), *noise)
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(buffer_size), sampler=RandomSampler(), batch_size=batch_size
        )

    def target_next_actions(self, batch: TensorDict) -> None:
        """Every group's target actor on the next observations (MADDPG's target input)."""
        with torch.no_grad():
            for loss in self.losses.values():
                with loss.target_actor_network_params.to_module(loss.actor_network):
                    loss.actor_network(batch["next"])

    def update(self) -> None:
        """One update of every group (the tutorial samples one batch per group)."""
        for g, loss in self.losses.items():
            batch = self.buffer.sample()
            self.target_next_actions(batch)
            out = loss(batch)
            for part, key in (("actor", "loss_actor"), ("critic", "loss_value")):
                opt = self.opts[g][part]
                out[key].backward()
                params = [p for group in opt.param_groups for p in group["params"]]
                torch.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
                opt.step()
                opt.zero_grad()
            self.updaters[g].step()


def run(
    env, steps: int, *, update_every: int = 100, learning_starts: int = 25_600, **kwargs
) -> dict:
    """Collect ``steps`` env steps with the reference, updating as ours does; returns timings."""
    ref = ReferenceMADDPG(env, **kwargs)
    num_envs = env.batch_size[0]
    collector = Collector(env, ref.policy, frames_per_batch=num_envs * 25, total_frames=-1)
    credit, frames, updates, update_s = 0.0, 0, 0, 0.0
    start = time.perf_counter()
    for batch in collector:
        ref.buffer.extend(batch.reshape(-1))
        frames += batch.numel()
        credit += batch.numel() / update_every
        due, credit = int(credit), credit - int(credit)
        if len(ref.buffer) >= learning_starts:
            t = time.perf_counter()
            for _ in range(due):
                ref.update()
            update_s += time.perf_counter() - t
            updates += due
        if frames >= steps:
            break
    collector.shutdown()
    return {
        "env_steps": frames,
        "wall_s": time.perf_counter() - start,
        "updates": updates,
        "update_s": update_s,
    }
