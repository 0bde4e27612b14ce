"""Adaptive Weighting (AW, the paper's section 3.2) as a wrapper around TorchRL's ``DDPGLoss``.

After an environment change the actor loss becomes a weighted mean over the minibatch
(paper, eq. 12), each sample weighted by its ``rew_i`` against its team's benchmark (eq. 13;
the formulas are :mod:`ace_torchrl.objectives.weights`, the benchmark
:mod:`ace_torchrl.objectives.benchmark`). The critic loss is untouched.

Why not TorchRL's ``priority_weight`` path: ``DDPGLoss`` multiplies *both* the actor and the
critic loss by it and reduces as ``(loss * w).sum() / w.sum()``. AW weighs the actor only,
and the literal ``"paper_signed"`` weights are signed: their sum can be ~0 or negative (a
blow-up or a sign flip). So this wrapper asks the wrapped loss for per-sample actor losses
and reduces them itself as ``mean(w * loss)`` (eq. 12's ``1/M sum``).
"""

from __future__ import annotations

import contextlib
import numbers
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import nn
from torchrl.objectives import DDPGLoss, LossModule

from ace_torchrl.compat import expand_like
from ace_torchrl.objectives._reduction import per_sample_actor_loss, reduce_as
from ace_torchrl.objectives.benchmark import REWARD_KEYS, RewardBenchmark, TeamRewardBenchmarks
from ace_torchrl.objectives.weights import (
    AW_MODES,
    AW_REWARDS,
    DEFAULT_AW_MODE,
    AWMode,
    BenchmarkStats,
    adaptive_weights,
    check_mode,
    weight_summary,
)

__all__ = [
    "AW_MODES",
    "AW_REWARDS",
    "DEFAULT_AW_MODE",
    "AdaptiveWeightingLoss",
    "RewardBenchmark",
    "TeamRewardBenchmarks",
    "adaptive_weights",
]

#: The wrapped loss's networks and parameters, readable on the wrapper (BenchMARL and other
#: TorchRL code read ``loss.actor_network_params``; ``SoftUpdate`` looks for ``target_*``).
_DELEGATED = (
    "actor_network",
    "value_network",
    "actor_network_params",
    "value_network_params",
    "target_actor_network_params",
    "target_value_network_params",
)
_STAT_KEYS = ("q05", "q50", "q95", "low_frac", "high_frac")
#: What the wrapper adds to the wrapped loss's outputs (without the per-team statistics).
AW_OUT_KEYS: tuple[str, ...] = (
    "loss_actor",
    "loss_value",
    "aw_active",
    "aw_benchmark",
    "weight_mean",
    "weight_abs_mean",
    "weight_redrawn_frac",
    *(f"weight_{k}" for k in _STAT_KEYS),
)


def _rew_key(reward_key: NestedKey, kind: str) -> NestedKey:
    """The ``rew_i`` key of a ``kind`` of reward (:data:`REWARD_KEYS`) beside a loss's
    ``reward_key``: the key itself for ``"step"``, its last name replaced otherwise.

    Examples:
        >>> _rew_key(("agent", "reward"), "return_to_go")
        ('agent', 'return_to_go')
        >>> _rew_key("reward", "step")
        'reward'
    """
    if kind == "step":
        return reward_key
    leaf = REWARD_KEYS[kind]
    return (*reward_key[:-1], leaf) if isinstance(reward_key, tuple) else leaf


class AdaptiveWeightingLoss(LossModule):
    """A TorchRL :class:`~torchrl.objectives.DDPGLoss` whose actor loss is adaptively weighted.

    * ``loss_value``: the wrapped loss's value loss, unchanged.
    * ``loss_actor``: inactive, exactly the wrapped loss's; active (after :meth:`on_change`
      and before the benchmark's first refresh it is still the plain loss, see
      :class:`~ace_torchrl.objectives.RewardBenchmark`), ``mean(w * l)`` over the minibatch
      (and agents), ``l`` the per-sample actor losses of the wrapped loss and
      ``w = weights(rew_i)``, ``rew_i`` read at ``("next", reward_key)``.
    * Diagnostics, not named ``loss_*`` (all float tensors): ``aw_active`` (1.0 or 0.0),
      ``aw_benchmark`` (the benchmark's mean, NaN without one), ``weight_mean``,
      ``weight_abs_mean``, ``weight_redrawn_frac``, and the weights' 5%, 50% and 95%
      quantiles and the fractions at the mode's lower and upper bounds, overall
      (``weight_q05`` ...) and, with a :class:`~ace_torchrl.objectives.TeamRewardBenchmarks`,
      per team (``weight_q05_<team>`` ...; all NaN while the weights are not applied).

    AW switches on with :meth:`on_change` (which also restarts the benchmark) and off when
    ``stop_criterion()`` returns True or ``max_duration`` episodes have completed since the
    change (checked at each forward).

    The wrapper is a drop-in for the wrapped loss in TorchRL code: its networks and
    parameters (``actor_network_params``, ``value_network_params`` and their
    ``target_*``) are the wrapped loss's, so ``SoftUpdate(aw, tau=...)`` and
    ``SoftUpdate(ddpg, tau=...)`` update the same targets; train ``aw.parameters()``.

    Args:
        loss: the :class:`~torchrl.objectives.DDPGLoss` to wrap (single-agent or one group of
            a multi-agent setting).

    Keyword Args:
        mode: one of :data:`AW_MODES` (:mod:`ace_torchrl.objectives.weights`). The default,
            ``"robust"`` (:data:`DEFAULT_AW_MODE`), weights a sample by where its ``rew_i``
            lies against the median of its team's benchmark window, for any sign of reward,
            and never negatively. ``"paper_signed"`` reverses the actor's gradient for samples
            below the benchmark; ``"one_plus"`` is inverted for negative rewards.
        benchmark: a :class:`~ace_torchrl.objectives.RewardBenchmark`, or
            :class:`~ace_torchrl.objectives.TeamRewardBenchmarks` for a loss over several
            teams; default ``RewardBenchmark(m, reward="step")``, of the wrapped loss's
            per-step reward. Its ``reward`` sets which ``rew_i`` the loss reads (below).
        m: episodes per benchmark when ``benchmark`` is not given (100).
        stop_criterion: called with no argument at each active forward; True ends AW.
        max_duration: end AW this many episodes after the change (``None``: no limit).
        eps: the smallest benchmark spread ``"robust"`` divides by. A window of equal
            values (spread 0, e.g. a sparse reward no episode of the window scored) then
            gives the weights 0, 1 and 2 by the sign of ``rew_i - median``.
        seed: seeds the generator of the ``"paper_signed"`` and ``"one_plus"`` redraws;
            ``None`` draws its seed from torch's global generator (``torch.manual_seed``
            sets it).

    The ``rew_i`` key is the benchmark's kind of reward beside the wrapped loss's reward key,
    as both are when the wrapper is built: the loss's ``(group, "reward")`` itself for a
    ``"step"`` benchmark, ``(group, "return_to_go")`` or ``(group, "episode_return")``
    (written by :func:`~ace_torchrl.objectives.add_return_keys`) for the others, so that each
    sample is weighed against a benchmark of the same kind. Set the loss's keys first (a
    later ``loss.set_keys(reward=...)`` does not reach it), or set it here,
    ``aw.set_keys(reward=...)``.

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
        >>> aw = AdaptiveWeightingLoss(ddpg, m=2)
        >>> updater = SoftUpdate(aw, tau=0.01)  # the wrapped loss's targets
        >>> td = TensorDict({"observation": torch.randn(8, 3), "action": torch.randn(8, 2),
        ...     "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...              "done": torch.zeros(8, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> aw.on_change()
        >>> aw.benchmark.add_episodes([torch.tensor([0.0, 1.0]), torch.tensor([0.5, 0.5])])
        True
        >>> out = aw(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_value']
        >>> float(out["aw_active"]), aw.benchmark.value
        (1.0, 0.5)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            reward: the ``rew_i`` read under ``"next"`` (default: the wrapped loss's reward).
        """

        reward: NestedKey = "reward"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = list(AW_OUT_KEYS)  # noqa: RUF012 (TorchRL's LossModule convention)

    def __init__(
        self,
        loss: DDPGLoss,
        *,
        mode: AWMode = DEFAULT_AW_MODE,
        benchmark: RewardBenchmark | TeamRewardBenchmarks | None = None,
        m: int = 100,
        stop_criterion: Callable[[], bool] | None = None,
        max_duration: int | None = None,
        eps: float = 1e-6,
        seed: int | None = None,
    ) -> None:
        if not isinstance(loss, DDPGLoss):
            raise TypeError(
                f"loss must be a torchrl.objectives.DDPGLoss, got {type(loss).__name__}"
            )
        check_mode(mode)
        if benchmark is not None and not isinstance(
            benchmark, (RewardBenchmark, TeamRewardBenchmarks)
        ):
            raise TypeError(
                "benchmark must be a RewardBenchmark or TeamRewardBenchmarks, got "
                f"{type(benchmark).__name__}"
            )
        if benchmark is None:  # of what it reads by default, the loss's per-step reward
            benchmark = RewardBenchmark(m, reward="step")  # (validates m)
        if max_duration is not None and (
            isinstance(max_duration, bool)
            or not isinstance(max_duration, numbers.Integral)
            or max_duration < 1
        ):
            raise ValueError(f"max_duration must be an int >= 1 or None, got {max_duration!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral)):
            raise ValueError(f"seed must be an int or None, got {seed!r}")
        if stop_criterion is not None and not callable(stop_criterion):
            raise TypeError("stop_criterion must be callable or None")
        if not (isinstance(eps, (int, float)) and eps > 0):
            raise ValueError(f"eps must be a number > 0, got {eps!r}")
        super().__init__()
        self.loss = loss
        self.mode = mode
        self.benchmark = benchmark
        self.stop_criterion = stop_criterion
        self.max_duration = None if max_duration is None else int(max_duration)
        self.eps = float(eps)
        self._active = False
        self._generator = torch.Generator()
        if seed is None:  # from torch's global generator, as TorchRL's noise modules draw:
            # torch.manual_seed sets it, and two losses built one after the other differ
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self._generator.manual_seed(int(seed))
        self._teams = dict(benchmark.sizes) if isinstance(benchmark, TeamRewardBenchmarks) else {}
        # one record of which targets have an updater: SoftUpdate(aw) marks the wrapped loss's
        self._has_update_associated = loss._has_update_associated
        self.set_keys(reward=_rew_key(loss.tensor_keys.reward, benchmark.reward))
        # the wrapped loss's own keys (pred_value...) too, and the per-team statistics: what
        # forward writes, so that select_out_keys can keep or drop any of them
        wrapped = getattr(loss, "out_keys_source", loss.out_keys)
        keys = list(dict.fromkeys([*wrapped, *AW_OUT_KEYS, *self.stat_keys]))
        self._out_keys = keys  # the source list (older tensordicts set it only once)
        self.out_keys = keys

    # ------------------------------------------------------------- the wrapped loss
    def __getattr__(self, name: str) -> Any:
        # before LossModule's own lookup, which would answer target_* with detached copies
        if name in _DELEGATED and "loss" in self._modules:
            return getattr(self._modules["loss"], name)
        return super().__getattr__(name)

    def named_children(self) -> Iterator[tuple[str, nn.Module]]:
        """The wrapper's children, plus the wrapped loss's ``target_*_params`` (for
        ``SoftUpdate``, which finds targets among a loss's children); the state dict and
        ``parameters()`` are unaffected (they hold the wrapped loss's once)."""
        yield from super().named_children()
        for name in ("target_actor_network_params", "target_value_network_params"):
            target = getattr(self._modules["loss"], name, None)
            if isinstance(target, nn.Module):
                yield name, target

    def children(self) -> Iterator[nn.Module]:
        """The real children only: ``apply``, ``to``/``_apply`` and ``train`` reach the targets
        once, through the wrapped loss (``named_children`` lists them a second time)."""
        for _, module in super().named_children():
            yield module

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        return  # AW has no value estimator of its own; the wrapped loss keeps its keys

    # the value estimator and the parameters' reset are the wrapped loss's: TorchRL code
    # calls them on the loss it trains with
    def make_value_estimator(self, value_type=None, **hyperparams) -> AdaptiveWeightingLoss:
        """The wrapped loss's :meth:`~torchrl.objectives.LossModule.make_value_estimator`."""
        self.loss.make_value_estimator(value_type, **hyperparams)
        return self

    @property
    def value_estimator(self):
        """The wrapped loss's value estimator (its TD targets are AW's)."""
        return self.loss.value_estimator

    @value_estimator.setter
    def value_estimator(self, value) -> None:
        self.loss.value_estimator = value

    def reset_parameters_recursive(self) -> None:
        """Re-initialise the wrapped loss's networks, as on the bare loss (LossModule's
        version looks only at modules outside ``_modules``, where the wrapped loss is)."""
        self.loss.reset_parameters_recursive()

    def load_state_dict(self, state_dict: Mapping[str, Any], *args: Any, **kwargs: Any):
        """``nn.Module.load_state_dict``, building the wrapped loss's default value estimator
        first when the state holds one (TorchRL builds it on a loss's first forward, so a
        fresh loss has no place for ``loss._value_estimator.*``), as TorchRL 0.15's
        ``LossModule.load_state_dict`` does for a bare loss."""
        if getattr(self.loss, "_value_estimator", None) is None and any(
            str(key).startswith("loss._value_estimator.") for key in state_dict
        ):
            self.loss._default_value_estimator()
        return super().load_state_dict(state_dict, *args, **kwargs)

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = set(self.loss.in_keys) | {unravel_key(("next", self.tensor_keys.reward))}
        return sorted(keys, key=str)

    @property
    def stat_keys(self) -> list[str]:
        """The weight-statistics output keys: overall, then per team when there are teams."""
        keys = [f"weight_{k}" for k in _STAT_KEYS]
        return keys + [f"weight_{k}_{team}" for team in self._teams for k in _STAT_KEYS]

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
        """The AW weights for ``rew_i`` values ``reward`` against the current benchmark.

        Unit weights when no benchmark exists yet (see
        :class:`~ace_torchrl.objectives.RewardBenchmark`). The redraws use this loss's own
        (CPU) generator on every device, so ``seed`` gives the same redraws on CPU and CUDA
        and a checkpoint's generator state resumes them on either.
        """
        return self._weights(reward)[0]

    def _weights(self, reward: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        stats = self.benchmark.stats
        if stats is None:
            ones = torch.ones_like(reward, dtype=torch.float32)
            return ones, torch.zeros_like(ones, dtype=torch.bool)
        gen = self._generator  # a CPU generator: the redraws are moved to reward's device
        if not isinstance(stats.mean, torch.Tensor):
            return adaptive_weights(reward, stats, self.mode, eps=self.eps, generator=gen)
        dev = reward.device
        mean, median, scale = (
            torch.as_tensor(x).to(dev) for x in (stats.mean, stats.median, stats.scale)
        )
        known = torch.isfinite(mean)  # teams without a benchmark yet keep unit weights
        filled = BenchmarkStats(
            torch.where(known, mean, 0.0),
            torch.where(known, median, 0.0),
            torch.where(known, scale, 1.0),
        )
        w, redrawn = adaptive_weights(reward, filled, self.mode, eps=self.eps, generator=gen)
        return torch.where(known, w, 1.0), redrawn & known

    def _stats(self, w: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """Quantiles and bound fractions, overall and per team (NaN when ``w`` is None)."""
        if w is None:
            nan = torch.tensor(float("nan"))
            return dict.fromkeys(self.stat_keys, nan)
        out = {f"weight_{k}": v for k, v in weight_summary(w, self.mode).items()}
        if self._teams:
            parts = w.reshape(w.shape[0], -1).split(list(self._teams.values()), dim=-1)
            for team, part in zip(self._teams, parts, strict=True):
                for k, v in weight_summary(part, self.mode).items():
                    out[f"weight_{k}_{team}"] = v
        return out

    # ---------------------------------------------------------------------- forward
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """DDPG's losses with the actor term adaptively weighted while AW is active."""
        # one batch, no parameter change between the two losses: a loss that can share
        # work between them (JointDDPGLoss's first layer) may, as in its own forward
        share = getattr(self.loss, "share_first_layer", None)
        with contextlib.nullcontext() if share is None else share():
            return self._forward(tensordict)

    def loss_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The wrapped loss's value loss and metadata (AW does not weigh it)."""
        return self.loss.loss_value(tensordict)

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The actor loss, weighted while AW is active, and its metadata: ``DDPGLoss``'s
        ``loss_actor`` with AW (:meth:`forward` also returns the weights' statistics)."""
        self._check_stop()
        return self._actor(tensordict)[:2]

    def _actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict, Any, Any]:
        """The actor loss, its metadata, and the weights and redraws (``None`` unweighted)."""
        if not (self._active and self.benchmark.stats is not None):
            return (*self.loss.loss_actor(tensordict), None, None)
        per_sample, meta = per_sample_actor_loss(self.loss, tensordict)
        reward = self._sample_rewards(tensordict, per_sample.shape)
        w, redrawn = self._weights(reward)
        w = w.to(per_sample.dtype)
        return reduce_as(self.loss, w * per_sample, tensordict), meta, w, redrawn

    def _forward(self, tensordict: TensorDictBase) -> TensorDict:
        self._check_stop()
        loss_value, metadata = self.loss_value(tensordict)
        loss_actor, meta_actor, w, redrawn = self._actor(tensordict)
        if w is None:
            w_mean = w_abs = torch.ones(())
            redrawn_frac = torch.zeros(())
        else:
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
                "aw_active": torch.tensor(float(self._active)),
                "aw_benchmark": torch.tensor(float("nan") if bench is None else bench),
                "weight_mean": w_mean,
                "weight_abs_mean": w_abs,
                "weight_redrawn_frac": redrawn_frac,
                **self._stats(w),
            },
            batch_size=[],
        )

    def _sample_rewards(self, tensordict: TensorDictBase, shape: torch.Size) -> torch.Tensor:
        """The sampled transitions' rewards, aligned with the per-sample actor losses."""
        key = unravel_key(("next", self.tensor_keys.reward))
        reward = tensordict.get(key, None)
        if reward is None:
            raise KeyError(
                f"AdaptiveWeightingLoss: the sample has no rew_i at {key} (the benchmark's "
                f"reward={self.benchmark.reward!r}): write it into each collector batch before "
                "storing it (add_return_keys writes a group's), point aw.set_keys(reward=...) "
                "at where it is, or use a benchmark of reward='step'"
            )
        reward = reward.detach()
        if reward.shape != shape:
            try:  # [B, 1] for [B]; a shared [B] or [B, 1] for per-agent [B, N]
                reward = expand_like(reward, shape)
            except (RuntimeError, ValueError):
                raise ValueError(
                    f"reward at {key} has shape {tuple(reward.shape)}, which does not match the "
                    f"per-sample actor loss {tuple(shape)}; set the reward key with "
                    "set_keys(reward=...) to the group's reward"
                ) from None
        return reward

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
        self.mode = check_mode(state["mode"])
        self.max_duration = state["max_duration"]
        self.eps = float(state["eps"])
        self.benchmark.load_state_dict(state["benchmark"])
        self._generator.set_state(state["generator"].cpu())  # a state loaded onto a GPU too
