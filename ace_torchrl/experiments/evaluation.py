"""Cross-play evaluation: deterministic episodes with trained or random teams."""

from __future__ import annotations

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from ace_torchrl.envs import HUNTER_GROUP, PREY_GROUP
from ace_torchrl.modules import JointPolicy

__all__ = ["PAIRINGS", "TEAMS", "evaluate"]

TEAMS = {HUNTER_GROUP: "hunters", PREY_GROUP: "prey"}
#: Evaluation pairings: (label, trained groups). The label's first letter is the hunters'
#: (T = trained, R = random), the second the prey's.
PAIRINGS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("TT", (HUNTER_GROUP, PREY_GROUP)),
    ("TR", (HUNTER_GROUP,)),
    ("RT", (PREY_GROUP,)),
    ("RR", ()),
)


@torch.no_grad()
def evaluate(env, agent, *, phase: int, trained: tuple[str, ...]) -> dict[str, float]:
    """Mean episode return per team over one deterministic episode in each of ``env``'s worlds.

    Groups not in ``trained`` act uniformly at random; trained ones use their actor without
    noise.
    """
    env.set_phase(phase)
    random_groups = [g for g in agent.layout.groups if g not in trained]
    policy = JointPolicy(agent.actor, random_groups=random_groups)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(env.max_steps, policy, auto_reset=True, break_when_any_done=False)
    return {
        TEAMS[g]: td["next", g, "episode_reward"][:, -1].mean().item() for g in agent.layout.groups
    }
