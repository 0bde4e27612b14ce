"""Adaptive Weighting (AW, the paper's section 3.2) as a wrapper around TorchRL's ``DDPGLoss``.

After an environment change the actor loss becomes a weighted mean over the minibatch
(paper, eq. 12), each sample weighted by its reward against a benchmark (eq. 13): the mean
per-step reward of the last ``m`` episodes in the new environment, refreshed every ``m``
episodes (:class:`RewardBenchmark`). The critic loss is untouched.

The extracted text of eq. 13 and its prose disagree; both readings are modes
(DESIGN.md 2.1), with ``d = rew - mean``:

* ``"paper"``: ``w = d / (rew + mean)``; ``w > 1`` is redrawn from U(0, 1), ``w < -1`` from
  U(-1, 0); a zero or non-finite denominator is redrawn by the sign of ``d`` (0 when
  ``d == 0``).
* ``"one_plus"``: ``w = 1 + paper_w``, in (0, 2): reduces to plain DDPG at convergence.
* ``"normalized"``: ``w = d / (|rew| + |mean| + eps)``, in (-1, 1): sign-correct when
  rewards are negative (MPE prey rewards are), no random redraw.

Why not TorchRL's ``priority_weight`` path: ``DDPGLoss`` multiplies *both* the actor and the
critic loss by it and reduces as ``(loss * w).sum() / w.sum()``. AW weighs the actor only,
and its weights are signed: their sum can be ~0 or negative (a blow-up or a sign flip). So
this wrapper asks the wrapped loss for per-sample actor losses and reduces them itself as
``mean(w * loss)`` (eq. 12's ``1/M sum``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.objectives import DDPGLoss, LossModule

__all__ = [
    "AW_MODES",
    "DEFAULT_AW_MODE",
    "AdaptiveWeightingLoss",
    "RewardBenchmark",
    "TeamRewardBenchmarks",
    "adaptive_weights",
]

AWMode = Literal["paper", "one_plus", "normalized"]
#: The weight formulas, DESIGN.md 2.1.
AW_MODES: tuple[str, ...] = ("paper", "one_plus", "normalized")
#: The default mode of `AdaptiveWeightingLoss`, `adaptive_weights` and the runner
#: (the one the paper-scale ablation measured best; README).
DEFAULT_AW_MODE: AWMode = "one_plus"


def _check_mode(mode: str) -> str:
    if mode not in AW_MODES:
        raise ValueError(f"mode must be one of {list(AW_MODES)}, got {mode!r}")
    return mode


def adaptive_weights(
    reward: torch.Tensor,
    mean: float | torch.Tensor,
    mode: AWMode = DEFAULT_AW_MODE,
    *,
    eps: float = 1e-8,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """AW weights (eq. 13) of ``reward`` against the benchmark ``mean``.

    ``mean`` is a number or a tensor broadcastable to ``reward`` (e.g. one value per agent).
    Returns ``(weights, redrawn)``: ``redrawn`` marks the entries the ``"paper"`` rule
    redrew at random (always all False for ``"normalized"``).

    Examples:
        >>> import torch
        >>> w, _ = adaptive_weights(torch.tensor([3.0, 1.0, -1.0]), 1.0, "normalized")
        >>> [round(v, 3) for v in w.tolist()]
        [0.5, 0.0, -1.0]
        >>> w, redrawn = adaptive_weights(torch.tensor([3.0, 1.0]), 1.0, "paper")
        >>> [round(v, 3) for v in w.tolist()], redrawn.tolist()
        ([0.5, 0.0], [False, False])
    """
    _check_mode(mode)
    reward = reward.float()
    mean = torch.as_tensor(mean, dtype=reward.dtype, device=reward.device)
    diff = reward - mean
    if mode == "normalized":
        w = diff / (reward.abs() + mean.abs() + eps)
        return w, torch.zeros_like(w, dtype=torch.bool)
    denom = reward + mean
    raw = diff / denom
    bad = ~torch.isfinite(raw) | (denom == 0)
    high = (raw > 1) | (bad & (diff > 0))
    low = (raw < -1) | (bad & (diff < 0))
    u = torch.rand(reward.shape, generator=generator, device=reward.device)
    w = torch.where(bad, torch.zeros_like(raw), raw)
    w = torch.where(high, u, w)
    w = torch.where(low, -u, w)
    redrawn = high | low
    if mode == "one_plus":
        w = 1.0 + w
    return w, redrawn


class RewardBenchmark:
    """The AW benchmark: mean per-step reward of the last ``m`` completed episodes.

    "The average reward of the previous ``k_n`` to ``k_n + m`` sets of training of the current
    environment, adjusted with the period of ``m`` sets" (section 3.2): the value is
    recomputed each time ``m`` more episodes have completed (over the most recent ``m``) and
    stays fixed in between. :meth:`on_change` restarts it for a new environment.

    **Before the first refresh after a change** (fewer than ``m`` episodes seen in the new
    environment) :attr:`value` is ``None``: there is no benchmark of the new environment yet,
    and :class:`AdaptiveWeightingLoss` then uses unit weights (the plain DDPG actor loss)
    rather than a benchmark from the old environment or from a handful of episodes.

    Args:
        m: episodes per benchmark (>= 1).

    Examples:
        >>> import torch
        >>> bench = RewardBenchmark(m=4)
        >>> bench.add_episodes(torch.tensor([25.0, 50.0, 0.0]), lengths=25)
        False
        >>> bench.value is None
        True
        >>> bench.add_episodes(torch.tensor([25.0]), lengths=25)  # 4th episode: refresh
        True
        >>> bench.value
        1.0
    """

    def __init__(self, m: int = 100) -> None:
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"m must be an int >= 1, got {m!r}")
        self.m = m
        self._recent: deque[float] = deque(maxlen=m)
        self._since_refresh = 0
        self._value: float | None = None
        self.episodes_since_change = 0
        self.num_changes = 0

    @property
    def value(self) -> float | None:
        """The current benchmark (per-step reward), ``None`` before the first refresh."""
        return self._value

    def on_change(self) -> None:
        """Restart for a new environment: forget every episode seen so far."""
        self._recent.clear()
        self._since_refresh = 0
        self._value = None
        self.episodes_since_change = 0
        self.num_changes += 1

    def add_episodes(self, returns: torch.Tensor, lengths: torch.Tensor | int) -> bool:
        """Record completed episodes; returns whether the benchmark was refreshed.

        Args:
            returns: ``[k]`` each episode's return (sum of its rewards; for a team, the mean
                over its agents).
            lengths: ``[k]`` or one int: each episode's number of steps.
        """
        returns = torch.as_tensor(returns, dtype=torch.float64).reshape(-1)
        lengths = torch.as_tensor(lengths, dtype=torch.float64).reshape(-1)
        if lengths.numel() == 1:
            lengths = lengths.expand_as(returns)
        if lengths.numel() != returns.numel():
            raise ValueError(
                f"lengths must be one int or one per episode, got {lengths.numel()} for {returns.numel()}"
            )
        if (lengths <= 0).any():
            raise ValueError("lengths must be >= 1")
        k = returns.numel()
        if k == 0:
            return False
        self._recent.extend((returns / lengths).tolist())
        self.episodes_since_change += k
        self._since_refresh += k
        if self._since_refresh >= self.m:
            self._since_refresh %= self.m
            self._value = float(sum(self._recent) / len(self._recent))
            return True
        return False

    def update(
        self,
        batch: TensorDictBase,
        group: str | None = None,
        *,
        episode_reward_key: NestedKey | None = None,
        done_key: NestedKey = ("next", "done"),
        step_count_key: NestedKey | None = ("next", "step_count"),
        episode_length: int | None = None,
    ) -> bool:
        """Read the episodes that completed in a collector batch; see :meth:`add_episodes`.

        Reads ``episode_reward_key`` (default ``("next", group, "episode_reward")``, TorchRL's
        ``RewardSum`` key) where ``done_key`` is set, averages it over the group's agents, and
        takes the lengths from ``step_count_key`` (``StepCounter``'s) or ``episode_length``.
        """
        if episode_reward_key is None:
            if group is None:
                raise ValueError("give group or episode_reward_key")
            episode_reward_key = ("next", group, "episode_reward")
        done = batch.get(done_key).reshape(batch.shape)
        if not done.any():
            return False
        ret = batch.get(episode_reward_key)[done]
        ret = ret.reshape(ret.shape[0], -1).mean(-1)
        if episode_length is not None:
            lengths: torch.Tensor | int = episode_length
        elif step_count_key is not None and step_count_key in batch.keys(True):
            lengths = batch.get(step_count_key).reshape(batch.shape)[done]
        else:
            raise ValueError(
                f"no {step_count_key!r} in the batch: pass episode_length or step_count_key"
            )
        return self.add_episodes(ret, lengths)

    def state_dict(self) -> dict[str, Any]:
        return {
            "m": self.m,
            "recent": list(self._recent),
            "since_refresh": self._since_refresh,
            "value": self._value,
            "episodes_since_change": self.episodes_since_change,
            "num_changes": self.num_changes,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.m = int(state["m"])
        self._recent = deque((float(v) for v in state["recent"]), maxlen=self.m)
        self._since_refresh = int(state["since_refresh"])
        self._value = None if state["value"] is None else float(state["value"])
        self.episodes_since_change = int(state["episodes_since_change"])
        self.num_changes = int(state["num_changes"])


class TeamRewardBenchmarks:
    """One :class:`RewardBenchmark` per team, read out per agent.

    For a loss whose rewards are laid out ``[B, N]`` over the agents of several teams (the
    joint MADDPG layout, :class:`~ace_torchrl.modules.JointLayout`): :attr:`value` is ``[N]``,
    each agent's entry its team's benchmark (NaN while that team has none yet). Each team's
    benchmark is the mean per-step reward of *its* last ``m`` episodes (DESIGN.md 2.2).

    Args:
        sizes: ``{team: n_agents}`` in the joint order.
        m: episodes per benchmark.

    Examples:
        >>> import torch
        >>> teams = TeamRewardBenchmarks({"adversary": 2, "agent": 1}, m=1)
        >>> teams.benchmarks["adversary"].add_episodes(torch.tensor([50.0]), 25)
        True
        >>> teams.value
        tensor([2., 2., nan])
    """

    def __init__(self, sizes: dict[str, int], m: int = 100) -> None:
        self.sizes = dict(sizes)
        self.benchmarks = {team: RewardBenchmark(m) for team in self.sizes}

    @property
    def value(self) -> torch.Tensor | None:
        values = [b.value for b in self.benchmarks.values()]
        if all(v is None for v in values):
            return None
        per_team = [float("nan") if v is None else v for v in values]
        return torch.tensor(per_team).repeat_interleave(torch.tensor(list(self.sizes.values())))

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
        for team, b in self.benchmarks.items():
            b.load_state_dict(state[team])


class AdaptiveWeightingLoss(LossModule):
    """A TorchRL :class:`~torchrl.objectives.DDPGLoss` whose actor loss is adaptively weighted.

    * ``loss_value``: the wrapped loss's value loss, unchanged.
    * ``loss_actor``: inactive, exactly the wrapped loss's; active (after :meth:`on_change`
      and before the benchmark's first refresh it is still the plain loss, see
      :class:`RewardBenchmark`), ``mean(w * l)`` over the minibatch (and agents), ``l`` the
      per-sample actor losses of the wrapped loss and ``w = weights(reward)`` from the
      sample's reward at ``("next", reward_key)``.
    * Diagnostics, not named ``loss_*``: ``aw_active``, ``aw_benchmark`` (NaN without one),
      ``weight_mean``, ``weight_abs_mean``, ``weight_redrawn_frac``.

    AW switches on with :meth:`on_change` (which also restarts the benchmark) and off when
    ``stop_criterion()`` returns True or ``max_duration`` episodes have completed since the
    change (checked at each forward).

    Target networks stay the wrapped loss's: build ``SoftUpdate`` on it (``SoftUpdate(ddpg,
    tau=...)``). Train ``aw.parameters()`` (the wrapped loss's).

    The weights never go through TorchRL's ``priority_weight`` key: ``DDPGLoss`` would apply
    them to the critic too and normalise by their sum, which is ~0 or negative for signed AW
    weights (module docstring).

    Args:
        loss: the :class:`~torchrl.objectives.DDPGLoss` to wrap (single-agent or one group of
            a multi-agent setting).

    Keyword Args:
        mode: ``"paper"``, ``"one_plus"`` or ``"normalized"`` (module docstring). The default,
            ``"one_plus"`` (:data:`DEFAULT_AW_MODE`), is the mode the paper-scale ablation
            measured best: the two signed modes turn most below-benchmark samples into
            negative weights, i.e. gradient *descent* on Q, and in five-seed runs they left
            the prey far less skilled with no significant gain for the hunters (README,
            "Results: the ablation at paper scale").
        benchmark: a :class:`RewardBenchmark`, or :class:`TeamRewardBenchmarks` for a loss
            over several teams; default ``RewardBenchmark(m)``.
        m: episodes per benchmark when ``benchmark`` is not given (100).
        stop_criterion: called with no argument at each active forward; True ends AW.
        max_duration: end AW this many episodes after the change (``None``: no limit).
        eps: the ``"normalized"`` denominator's guard.
        seed: seeds the generator of the ``"paper"`` redraws.

    The reward key follows the wrapped loss's unless set here: ``aw.set_keys(reward=...)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import Actor, ValueOperator
        >>> from torchrl.objectives import DDPGLoss, SoftUpdate
        >>> class Q(torch.nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.net = torch.nn.Linear(5, 1)
        ...     def forward(self, obs, act):
        ...         return self.net(torch.cat([obs, act], -1))
        >>> actor = Actor(torch.nn.Linear(3, 2))
        >>> ddpg = DDPGLoss(actor, ValueOperator(Q(), in_keys=["observation", "action"]))
        >>> updater = SoftUpdate(ddpg, tau=0.01)  # targets belong to the wrapped loss
        >>> aw = AdaptiveWeightingLoss(ddpg, mode="normalized", m=2)
        >>> td = TensorDict({"observation": torch.randn(8, 3), "action": torch.randn(8, 2),
        ...     "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...              "done": torch.zeros(8, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> aw.on_change()
        >>> aw.benchmark.add_episodes(torch.tensor([0.0, 2.5]), lengths=25)
        True
        >>> out = aw(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_value']
        >>> bool(out["aw_active"]), round(aw.benchmark.value, 3)
        (True, 0.05)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            reward: the per-step reward read under ``"next"`` (default: the wrapped loss's).
        """

        reward: NestedKey = "reward"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [  # noqa: RUF012 (TorchRL's LossModule convention)
        "loss_actor",
        "loss_value",
        "aw_active",
        "aw_benchmark",
        "weight_mean",
        "weight_abs_mean",
        "weight_redrawn_frac",
    ]

    def __init__(
        self,
        loss: DDPGLoss,
        *,
        mode: AWMode = DEFAULT_AW_MODE,
        benchmark: RewardBenchmark | TeamRewardBenchmarks | None = None,
        m: int = 100,
        stop_criterion: Callable[[], bool] | None = None,
        max_duration: int | None = None,
        eps: float = 1e-8,
        seed: int | None = None,
    ) -> None:
        if not isinstance(loss, DDPGLoss):
            raise TypeError(
                f"loss must be a torchrl.objectives.DDPGLoss, got {type(loss).__name__}"
            )
        _check_mode(mode)
        if benchmark is not None and not isinstance(
            benchmark, (RewardBenchmark, TeamRewardBenchmarks)
        ):
            raise TypeError(
                "benchmark must be a RewardBenchmark or TeamRewardBenchmarks, got "
                f"{type(benchmark).__name__}"
            )
        if benchmark is None:
            benchmark = RewardBenchmark(m)  # validates m
        if max_duration is not None and (
            isinstance(max_duration, bool) or not isinstance(max_duration, int) or max_duration < 1
        ):
            raise ValueError(f"max_duration must be an int >= 1 or None, got {max_duration!r}")
        if stop_criterion is not None and not callable(stop_criterion):
            raise TypeError("stop_criterion must be callable or None")
        if not (isinstance(eps, (int, float)) and eps > 0):
            raise ValueError(f"eps must be a number > 0, got {eps!r}")
        super().__init__()
        self.loss = loss
        self.mode = mode
        self.benchmark = benchmark
        self.stop_criterion = stop_criterion
        self.max_duration = max_duration
        self.eps = float(eps)
        self._active = False
        self._generator = torch.Generator()
        self._generator.manual_seed(0 if seed is None else int(seed))
        self.set_keys(reward=loss.tensor_keys.reward)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        return  # AW has no value estimator of its own; the wrapped loss keeps its keys

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = set(self.loss.in_keys) | {unravel_key(("next", self.tensor_keys.reward))}
        return sorted(keys, key=str)

    # ----------------------------------------------------------------------- switch
    @property
    def active(self) -> bool:
        """Whether the actor loss is weighted."""
        return self._active

    def on_change(self) -> None:
        """The environment changed: activate AW and restart the benchmark."""
        self._active = True
        self.benchmark.on_change()

    def deactivate(self) -> None:
        """Switch AW off: the actor loss is plain DDPG again."""
        self._active = False

    def _check_stop(self) -> None:
        if not self._active:
            return
        expired = (
            self.max_duration is not None
            and self.benchmark.episodes_since_change >= self.max_duration
        )
        if expired or (self.stop_criterion is not None and self.stop_criterion()):
            self._active = False

    # ---------------------------------------------------------------------- weights
    def weights(self, reward: torch.Tensor) -> torch.Tensor:
        """The AW weights for per-step rewards ``reward`` against the current benchmark.

        Unit weights when no benchmark exists yet (see :class:`RewardBenchmark`). The
        ``"paper"`` redraws use this loss's own generator.
        """
        return self._weights(reward)[0]

    def _weights(self, reward: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.benchmark.value
        if mean is None:
            ones = torch.ones_like(reward, dtype=torch.float32)
            return ones, torch.zeros_like(ones, dtype=torch.bool)
        gen = self._generator if reward.device.type == "cpu" else None
        if not isinstance(mean, torch.Tensor):
            return adaptive_weights(reward, mean, self.mode, eps=self.eps, generator=gen)
        mean = mean.to(reward.device)
        known = torch.isfinite(mean)  # teams without a benchmark yet keep unit weights
        w, redrawn = adaptive_weights(
            reward, torch.where(known, mean, 0.0), self.mode, eps=self.eps, generator=gen
        )
        return torch.where(known, w, 1.0), redrawn & known

    # ---------------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """DDPG's losses with the actor term adaptively weighted while AW is active."""
        self._check_stop()
        loss_value, metadata = self.loss.loss_value(tensordict)
        weighted = self._active and self.benchmark.value is not None
        if not weighted:
            loss_actor, meta_actor = self.loss.loss_actor(tensordict)
            w_mean = w_abs = torch.ones(())
            redrawn_frac = torch.zeros(())
        else:
            per_sample, meta_actor = self._per_sample_actor_loss(tensordict)
            reward = self._sample_rewards(tensordict, per_sample.shape)
            w, redrawn = self._weights(reward)
            w = w.to(per_sample.dtype)
            loss_actor = (w * per_sample).mean()
            w_mean, w_abs = w.mean().detach(), w.abs().mean().detach()
            redrawn_frac = redrawn.float().mean()
        metadata.update(meta_actor)
        bench = self.benchmark.value
        if isinstance(bench, torch.Tensor):
            bench = float(bench.nanmean()) if torch.isfinite(bench).any() else None
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_value": loss_value,
                **metadata,
                "aw_active": torch.tensor(self._active),
                "aw_benchmark": torch.tensor(float("nan") if bench is None else bench),
                "weight_mean": w_mean,
                "weight_abs_mean": w_abs,
                "weight_redrawn_frac": redrawn_frac,
            },
            batch_size=[],
        )

    def _sample_rewards(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor:
        """The sampled transitions' rewards, aligned with the per-sample actor losses."""
        key = unravel_key(("next", self.tensor_keys.reward))
        reward = tensordict.get(key).detach()
        if reward.shape != shape and reward.shape[-1:] == (1,):
            reward = reward.squeeze(-1)
        if reward.shape != shape:
            try:
                reward = reward.expand(shape)
            except RuntimeError:
                raise ValueError(
                    f"reward at {key} has shape {tuple(reward.shape)}, which does not match the "
                    f"per-sample actor loss {tuple(shape)}; set the reward key with "
                    "set_keys(reward=...) to the group's reward"
                ) from None
        return reward

    def _per_sample_actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The wrapped loss's actor loss, unreduced (its own code, reduction ``"none"``)."""
        reduction = self.loss.reduction
        self.loss.reduction = "none"
        try:
            return self.loss.loss_actor(tensordict)
        finally:
            self.loss.reduction = reduction

    # ------------------------------------------------------------------------ state
    def get_extra_state(self) -> dict[str, Any]:
        return {
            "active": self._active,
            "mode": self.mode,
            "max_duration": self.max_duration,
            "eps": self.eps,
            "benchmark": self.benchmark.state_dict(),
            "generator": self._generator.get_state(),
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self._active = bool(state["active"])
        self.mode = _check_mode(state["mode"])
        self.max_duration = state["max_duration"]
        self.eps = float(state["eps"])
        self.benchmark.load_state_dict(state["benchmark"])
        self._generator.set_state(state["generator"])
