"""The AW benchmark (the paper's section 3.2) and the ``rew_i`` values it is computed from.

``rew_i`` (DESIGN.md 2.2) is one of :data:`~ace_torchrl.objectives.weights.AW_REWARDS`:

* ``"step"``: the sampled transition's reward, TorchRL's ``("next", group, "reward")``;
* ``"return_to_go"``: its discounted return to the end of its episode,
  ``("next", group, "return_to_go")``;
* ``"episode_return"``: the undiscounted return of its whole episode,
  ``("next", group, "episode_return")``.

The last two are written into a collector batch by :func:`add_return_keys` before the batch
is stored, so they travel through the replay buffer like any other key. The benchmark of a
team is always on the same scale as its ``rew_i``: the statistics
(:class:`~ace_torchrl.objectives.weights.BenchmarkStats`) of the ``rew_i`` values of its last
``m`` completed episodes in the current environment, refreshed every ``m`` episodes.
"""

from __future__ import annotations

import numbers
from collections import deque
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ace_torchrl.objectives.weights import (
    DEFAULT_AW_REWARD,
    AWReward,
    BenchmarkStats,
    check_reward,
)

__all__ = [
    "REWARD_KEYS",
    "RewardBenchmark",
    "TeamRewardBenchmarks",
    "add_return_keys",
    "episode_values",
]

#: The key (under ``("next", group)``) that holds each kind of ``rew_i``.
REWARD_KEYS: dict[str, str] = {
    "step": "reward",
    "return_to_go": "return_to_go",
    "episode_return": "episode_return",
}


def _time_major(x: torch.Tensor, ndim: int) -> torch.Tensor:
    """``[*batch, T, ...]`` with one leading batch dim (``[T, ...]`` gets one)."""
    return x.unsqueeze(0) if ndim == 1 else x.flatten(0, ndim - 2)


def _complete(done: torch.Tensor) -> torch.Tensor:
    """``[E, T]``: the steps whose episode ends inside the batch (a done at or after them)."""
    return done.flip(-1).cummax(-1).values.flip(-1)


def add_return_keys(
    batch: TensorDictBase,
    groups: Sequence[str],
    *,
    gamma: float,
    done_key: NestedKey = ("next", "done"),
) -> TensorDictBase:
    """Write ``("next", group, "return_to_go")`` and ``("next", group, "episode_return")``.

    ``batch`` is a collector batch ``[*envs, T]`` (time last). The return-to-go is
    ``G_t = r_t + gamma * G_{t+1}`` within an episode; the episode return is the sum of its
    rewards (RewardSum's ``("next", group, "episode_reward")`` at its last step when the
    batch has it, else the sum over the episode's steps in the batch), given to every step
    of it. Steps of an episode that the batch cuts (no done
    after them in the batch) get NaN, which Adaptive Weighting treats as weight 1. A
    collector that delivers whole episodes (``frames_per_batch`` a multiple of the episode
    length with synchronous resets, as the runner's) leaves none.

    Returns ``batch``, changed in place.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([[False, True, False]]).unsqueeze(-1)
        >>> batch = TensorDict({"next": {"done": done,
        ...     "a": {"reward": torch.tensor([[1.0, 2.0, 4.0]]).reshape(1, 3, 1, 1)}}}, [1, 3])
        >>> out = add_return_keys(batch, ["a"], gamma=0.5)
        >>> out["next", "a", "return_to_go"].flatten().tolist()
        [2.0, 2.0, nan]
        >>> out["next", "a", "episode_return"].flatten().tolist()
        [3.0, 3.0, nan]
    """
    ndim = batch.batch_dims
    done = _time_major(batch.get(done_key).reshape(batch.shape), ndim)  # [E, T]
    complete = _complete(done)
    steps = done.shape[-1]
    for group in groups:
        reward = batch.get(("next", group, "reward"))
        r = _time_major(reward, ndim).float()  # [E, T, *agent]
        extra = r.dim() - 2
        d = done.reshape(*done.shape, *([1] * extra))
        rtg = torch.empty_like(r)
        ret = torch.empty_like(r)
        g = torch.zeros_like(r[:, 0])
        total = torch.zeros_like(r[:, 0])
        for t in range(steps - 1, -1, -1):  # backwards: a done cuts the recursion
            keep = ~d[:, t]
            g = r[:, t] + gamma * g * keep
            rtg[:, t] = g
            total = torch.where(d[:, t], r[:, t], r[:, t] + total)
            ret[:, t] = total
        ep_ret = torch.empty_like(r)
        current = torch.full_like(r[:, 0], float("nan"))
        summed = ("next", group, "episode_reward")
        if summed in batch.keys(True):
            # RewardSum's return at the episode's last step (exact even for an episode that
            # began in an earlier batch), spread back over the episode's steps
            src = _time_major(batch.get(summed), ndim).float()
            for t in range(steps - 1, -1, -1):
                current = torch.where(d[:, t], src[:, t], current)
                ep_ret[:, t] = current
        else:
            # the sum of the episode's rewards in this batch, spread from its first step
            start = torch.ones_like(done)
            start[:, 1:] = done[:, :-1]
            for t in range(steps):
                first = start[:, t].reshape(-1, *([1] * extra))
                current = torch.where(first, ret[:, t], current)
                ep_ret[:, t] = current
        mask = complete.reshape(*complete.shape, *([1] * extra))
        nan = torch.tensor(float("nan"), dtype=r.dtype, device=r.device)
        for key, value in (("return_to_go", rtg), ("episode_return", ep_ret)):
            value = torch.where(mask, value, nan).reshape(reward.shape)
            batch.set(("next", group, key), value.to(reward.dtype))
    return batch


def episode_values(
    batch: TensorDictBase,
    key: NestedKey,
    *,
    per_episode: bool = False,
    done_key: NestedKey = ("next", "done"),
) -> list[torch.Tensor]:
    """The ``rew_i`` values at ``key`` of every episode that ends in ``batch``, one tensor each.

    With ``per_episode`` (``"episode_return"``) one value per agent is taken at the episode's
    last step; otherwise every step of the episode that lies in the batch contributes.
    """
    ndim = batch.batch_dims
    done = _time_major(batch.get(done_key).reshape(batch.shape), ndim)  # [E, T]
    values = _time_major(batch.get(key), ndim).detach().float()
    values = values.reshape(*done.shape, -1)  # [E, T, agents]
    if per_episode:
        return list(values[done].unbind(0))
    # episode number of each step within its row; a row's steps after its last done belong
    # to an episode that ends in a later batch
    number = done.long().cumsum(-1) - done.long()
    complete = _complete(done)
    offsets = torch.cumsum(done.sum(-1), 0) - done.sum(-1)
    ids = (number + offsets.unsqueeze(-1))[complete]
    flat = values[complete]  # [S, agents]
    if ids.numel() == 0:
        return []
    order = torch.argsort(ids, stable=True)
    counts = torch.bincount(ids, minlength=int(done.sum())).tolist()
    return [v.reshape(-1) for v in flat[order].split(counts)]


# the keys of RewardBenchmark.state_dict, which load_state_dict checks
_STATE_KEYS = (
    "m",
    "reward",
    "recent",
    "since_refresh",
    "stats",
    "episodes_since_change",
    "num_changes",
)


class RewardBenchmark:
    """The AW benchmark of one team: statistics of its last ``m`` episodes' ``rew_i`` values.

    "The average reward of the previous ``k_n`` to ``k_n + m`` sets of training of the current
    environment, adjusted with the period of ``m`` sets" (section 3.2): the statistics are
    recomputed each time ``m`` more episodes have completed (over the most recent ``m``) and
    stay fixed in between. :meth:`on_change` restarts the benchmark for a new environment.

    **Before the first refresh after a change** (fewer than ``m`` episodes in the new
    environment) :attr:`stats` and :attr:`value` are ``None``: there is no benchmark of the
    new environment yet, and :class:`~ace_torchrl.objectives.AdaptiveWeightingLoss` then
    uses unit weights (the plain DDPG actor loss).

    Args:
        m: episodes per benchmark (>= 1).
        reward: which ``rew_i`` the team's values are (it only picks the batch key that
            :meth:`update` reads).

    Examples:
        >>> import torch
        >>> bench = RewardBenchmark(m=2)
        >>> bench.add_episodes([torch.tensor([0.0, 0.0, 10.0])])
        False
        >>> bench.add_episodes([torch.tensor([0.0, 2.0, 0.0])])  # 2nd episode: refresh
        True
        >>> bench.value, bench.stats.median
        (2.0, 0.0)
    """

    def __init__(self, m: int = 100, *, reward: AWReward = DEFAULT_AW_REWARD) -> None:
        if isinstance(m, bool) or not isinstance(m, numbers.Integral) or m < 1:
            raise ValueError(f"m must be an int >= 1, got {m!r}")
        self.m = m = int(m)  # a numpy integer too, as the sampler takes
        self.reward = check_reward(reward)
        self._recent: deque[torch.Tensor] = deque(maxlen=m)
        self._since_refresh = 0
        self._stats: BenchmarkStats | None = None
        self.episodes_since_change = 0
        self.num_changes = 0

    @property
    def stats(self) -> BenchmarkStats | None:
        """Mean, median and spread of the window's ``rew_i`` values; ``None`` before one."""
        return self._stats

    @property
    def value(self) -> float | None:
        """The paper's benchmark ``mean`` (of ``rew_i``), ``None`` before the first refresh."""
        return None if self._stats is None else float(self._stats.mean)

    def on_change(self) -> None:
        """Restart for a new environment: forget every episode seen so far."""
        self._recent.clear()
        self._since_refresh = 0
        self._stats = None
        self.episodes_since_change = 0
        self.num_changes += 1

    def add_episodes(self, values: Sequence[torch.Tensor]) -> bool:
        """Record completed episodes, each a 1-D tensor of its ``rew_i`` values.

        Returns whether the benchmark was refreshed.
        """
        k = len(values)
        if k == 0:
            return False
        self._recent.extend(torch.as_tensor(v, dtype=torch.float32).reshape(-1) for v in values)
        self.episodes_since_change += k
        self._since_refresh += k
        if self._since_refresh >= self.m:
            self._since_refresh %= self.m
            recent = list(self._recent)  # a restored window may sit on another device
            device = recent[-1].device  # (a CUDA run's state mapped to the CPU, say)
            self._stats = BenchmarkStats.of(torch.cat([v.to(device) for v in recent]))
            return True
        return False

    def update(
        self,
        batch: TensorDictBase,
        group: str | None = None,
        *,
        key: NestedKey | None = None,
        done_key: NestedKey = ("next", "done"),
    ) -> bool:
        """Read the episodes that completed in a collector batch (``[*envs, T]``).

        ``key`` defaults to ``("next", group, REWARD_KEYS[self.reward])``; for
        ``"return_to_go"`` and ``"episode_return"`` call :func:`add_return_keys` first.
        """
        if key is None:
            if group is None:
                raise ValueError("give group or key")
            key = ("next", group, REWARD_KEYS[self.reward])
        per_episode = self.reward == "episode_return"
        return self.add_episodes(
            episode_values(batch, key, per_episode=per_episode, done_key=done_key)
        )

    def state_dict(self) -> dict[str, Any]:
        stats = self._stats
        return {
            "m": self.m,
            "reward": self.reward,
            "recent": [v.clone() for v in self._recent],
            "since_refresh": self._since_refresh,
            "stats": None if stats is None else (stats.mean, stats.median, stats.scale),
            "episodes_since_change": self.episodes_since_change,
            "num_changes": self.num_changes,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the window; a state saved for another ``rew_i`` (``reward``) is refused,
        since the AW loss reads its rewards by this benchmark's kind, set at construction."""
        missing = sorted(set(_STATE_KEYS) - set(state))  # (no state_dict(): it clones)
        if missing:
            teams = " (a TeamRewardBenchmarks state, by team?)" if "reward" in missing else ""
            raise ValueError(
                f"RewardBenchmark.load_state_dict: the state lacks {missing}: it is not a "
                f"RewardBenchmark's{teams}; saved keys: {sorted(state)}"
            )
        saved = check_reward(state["reward"])
        if saved != self.reward:
            raise ValueError(
                f"RewardBenchmark.load_state_dict: the state was saved with reward={saved!r}, "
                f"this benchmark has reward={self.reward!r} (its loss reads that reward): "
                f"build it with reward={saved!r}, or start without the state"
            )
        self.m = int(state["m"])
        self._recent = deque((torch.as_tensor(v) for v in state["recent"]), maxlen=self.m)
        self._since_refresh = int(state["since_refresh"])
        self._stats = None if state["stats"] is None else BenchmarkStats(*state["stats"])
        self.episodes_since_change = int(state["episodes_since_change"])
        self.num_changes = int(state["num_changes"])


class TeamRewardBenchmarks:
    """One :class:`RewardBenchmark` per team, read out per agent.

    For a loss whose ``rew_i`` are laid out ``[B, N]`` over the agents of several teams (the
    joint MADDPG layout, :class:`~ace_torchrl.modules.JointLayout`): :attr:`stats` holds
    ``[N]`` tensors, each agent's entry its team's (NaN while that team has none yet).

    Args:
        sizes: ``{team: n_agents}`` in the joint order.
        m: episodes per benchmark.
        reward: the ``rew_i`` of every team.

    Examples:
        >>> import torch
        >>> teams = TeamRewardBenchmarks({"adversary": 2, "agent": 1}, m=1)
        >>> teams.benchmarks["adversary"].add_episodes([torch.tensor([2.0, 2.0])])
        True
        >>> teams.value
        tensor([2., 2., nan])
    """

    def __init__(
        self, sizes: dict[str, int], m: int = 100, *, reward: AWReward = DEFAULT_AW_REWARD
    ) -> None:
        self.sizes = dict(sizes)
        self.reward = check_reward(reward)
        self.benchmarks = {team: RewardBenchmark(m, reward=reward) for team in self.sizes}

    def _per_agent(self, field: str) -> torch.Tensor:
        per_team = [
            float("nan") if b.stats is None else float(getattr(b.stats, field))
            for b in self.benchmarks.values()
        ]
        return torch.tensor(per_team).repeat_interleave(torch.tensor(list(self.sizes.values())))

    @property
    def stats(self) -> BenchmarkStats | None:
        if all(b.stats is None for b in self.benchmarks.values()):
            return None
        return BenchmarkStats(*(self._per_agent(f) for f in ("mean", "median", "scale")))

    @property
    def value(self) -> torch.Tensor | None:
        """Each agent's team benchmark ``mean`` ``[N]``; ``None`` while no team has one."""
        stats = self.stats
        return None if stats is None else stats.mean

    @property
    def episodes_since_change(self) -> int:
        return max(b.episodes_since_change for b in self.benchmarks.values())

    def on_change(self) -> None:
        for b in self.benchmarks.values():
            b.on_change()

    def update(self, batch: TensorDictBase, **kwargs: Any) -> bool:
        """:meth:`RewardBenchmark.update` for every team (its group's keys); any refresh."""
        refreshed = [b.update(batch, team, **kwargs) for team, b in self.benchmarks.items()]
        return any(refreshed)

    def state_dict(self) -> dict[str, Any]:
        return {team: b.state_dict() for team, b in self.benchmarks.items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore every team's benchmark; a state saved for other teams is refused, naming
        both, before any team is loaded."""
        if sorted(state) != sorted(self.benchmarks):
            raise ValueError(
                f"TeamRewardBenchmarks.load_state_dict: the state was saved for teams "
                f"{sorted(state)}, these benchmarks are for {sorted(self.benchmarks)}"
            )
        for team, b in self.benchmarks.items():
            b.load_state_dict(state[team])
