"""ACE-D's pieces dropped into a plain TorchRL training loop (no ace_torchrl runner).

TorchRL's own per-group DDPG (a ``DDPGLoss`` and ``SoftUpdate`` per group, as in TorchRL's
competitive multi-agent tutorial), to which ACE-D adds three things:

* ``ScreenedReplayBuffer`` instead of a ``TensorDictReplayBuffer`` (Experience Screening);
* ``AdaptiveWeightingLoss`` around each group's ``DDPGLoss`` (Adaptive Weighting);
* ``EnvChangeHook`` to fire the preset's scheduled change and tell both.

    python examples/components_in_torchrl.py --episodes 600 --num-envs 50
"""

from __future__ import annotations

import argparse

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage
from torchrl.modules import AdditiveGaussianModule, MultiAgentMLP, ProbabilisticActor, TanhDelta
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from ace_torchrl.compat import Collector  # torchrl's, with one keyword on every release
from ace_torchrl.data import ScreenedReplayBuffer
from ace_torchrl.envs import get_preset
from ace_torchrl.objectives import AdaptiveWeightingLoss, RewardBenchmark, add_return_keys
from ace_torchrl.trainers import EnvChangeHook

GAMMA = 0.95  # the TD target's discount, and AW's return-to-go's: one gamma, as the runner's


def group_loss(env, group: str) -> DDPGLoss:
    """TorchRL's tutorial DDPG for one group (its critic sees the group's agents)."""
    n, obs = env.full_observation_spec[group, "observation"].shape[-2:]
    spec = env.full_action_spec[group, "action"]
    act = spec.shape[-1]
    actor = ProbabilisticActor(
        TensorDictModule(
            MultiAgentMLP(
                obs, act, n_agents=n, centralized=False, share_params=False, depth=2, num_cells=64
            ),
            in_keys=[(group, "observation")],
            out_keys=[(group, "param")],
        ),
        in_keys=[(group, "param")],
        out_keys=[(group, "action")],
        distribution_class=TanhDelta,
        distribution_kwargs={"low": spec.space.low[0], "high": spec.space.high[0]},
        spec=spec,
    )
    critic = TensorDictSequential(
        TensorDictModule(
            lambda o, a: torch.cat([o, a], -1),
            in_keys=[(group, "observation"), (group, "action")],
            out_keys=[(group, "obs_action")],
        ),
        TensorDictModule(
            MultiAgentMLP(
                obs + act,
                1,
                n_agents=n,
                centralized=True,
                share_params=False,
                depth=2,
                num_cells=64,
            ),
            in_keys=[(group, "obs_action")],
            out_keys=[(group, "state_action_value")],
        ),
    )
    loss = DDPGLoss(actor, critic, delay_value=True, use_prioritized_weights=False)
    loss.set_keys(
        state_action_value=(group, "state_action_value"),
        reward=(group, "reward"),
        done=(group, "done"),
        terminated=(group, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    return loss


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--num-envs", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)

    preset = get_preset("ablation").with_episodes(args.episodes)
    env = preset.make_env("vmas", num_envs=args.num_envs, seed=args.seed)
    groups = list(env.full_action_spec.keys())
    ddpg = {g: group_loss(env, g) for g in groups}
    updaters = [SoftUpdate(loss, tau=0.01) for loss in ddpg.values()]
    # rew_i is the return-to-go, as in the runner: the loss reads ("next", g, "return_to_go")
    losses = {
        g: AdaptiveWeightingLoss(
            loss, mode="robust", benchmark=RewardBenchmark(args.num_envs, reward="return_to_go")
        )
        for g, loss in ddpg.items()
    }
    optimizers = {g: torch.optim.Adam(loss.parameters(), lr=1e-3) for g, loss in losses.items()}
    # sigma anneals from 0.5 to 0.1 over the run's frames: `step(frames)` after each batch
    noise = [
        AdditiveGaussianModule(
            env.full_action_spec[g, "action"],
            sigma_init=0.5,
            sigma_end=0.1,
            annealing_num_steps=args.episodes * 25,
            action_key=(g, "action"),
        )
        for g in groups
    ]
    policy = TensorDictSequential(*(loss.actor_network for loss in ddpg.values()), *noise)
    buffer = ScreenedReplayBuffer(storage=LazyTensorStorage(100_000), batch_size=256)
    collector = Collector(
        env,
        policy,
        frames_per_batch=args.num_envs * 25,
        total_frames=args.episodes * 25,
        auto_register_policy_transforms=False,  # no recurrent module: no InitTracker needed
    )
    hook = EnvChangeHook(
        preset.schedule,
        env,
        collector=collector,
        on_change=[
            lambda p, e: buffer.mark_change(),
            *(lambda p, e, lo=lo: lo.on_change() for lo in losses.values()),
        ],
    )

    # one update per 4 worlds' episodes a batch, at least one (fewer than 4 worlds gave none)
    updates_per_batch = max(1, args.num_envs // 4)
    last: dict[str, float] = {}
    for batch in collector:
        hook.count(batch)
        add_return_keys(batch, groups, gamma=GAMMA)  # the return-to-go AW reads
        buffer.extend(batch.reshape(-1))
        for g, loss in losses.items():
            loss.benchmark.update(batch, g)
            last[g] = (
                batch["next", g, "episode_reward"][batch["next", "done"].squeeze(-1)].mean().item()
            )
        for _ in range(updates_per_batch):
            if not buffer.can_sample():  # Experience Screening waits for a full window
                break
            sample = buffer.sample()
            for g, loss in losses.items():
                out = loss(sample.clone())
                optimizers[g].zero_grad()
                (out["loss_actor"] + out["loss_value"]).backward()
                optimizers[g].step()
            for updater in updaters:
                updater.step()
        for module in noise:  # as TorchRL's multi-agent DDPG tutorial does
            module.step(batch.numel())
        hook.step()
        print(
            f"episodes {hook.episodes:5d}  phase {hook.phase}  screening {buffer.screening!s:5}  "
            + "  ".join(f"{g} {v:7.2f}" for g, v in last.items())
        )
    collector.shutdown()
    return last


if __name__ == "__main__":
    main()
