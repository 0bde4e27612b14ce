"""The Adaptive Weighting formulas (the paper's eq. 13, DESIGN.md 2.1-2.2), as pure functions.

Each mode maps a sample's ``rew_i`` and its team's benchmark to a weight on its actor loss.
With ``d = rew - mean``:

* ``"paper_signed"``: the prose of section 3.2 read literally, ``w = d / (rew + mean)``;
  ``w > 1`` is redrawn from U(0, 1), ``w < -1`` from U(-1, 0), a zero or non-finite
  denominator by the sign of ``d``. Weights lie in ``[-1, 1]``. **It reverses the actor's
  gradient** for every sample with ``w < 0`` (gradient descent on Q), and the ratio is
  meaningful only when ``rew`` and ``mean`` are both positive; with sparse or negative rewards
  most weights are redrawn at random.
* ``"one_plus"``: the extracted formula read literally, ``w = 1 + paper_signed``, in
  ``[0, 2]``: no reversal, plain DDPG at ``rew == mean``. Its ratio is **inverted for
  negative rewards** (a prey step with reward -10 against a mean of -0.5 gets ~1.9, the
  highest weight) and collapses to 0 for sparse ``{0, 10}`` rewards below a positive mean.
* ``"robust"``: the prose's intent for any sign of reward, ``w = 1 + tanh((rew - med) / s)``
  in ``[0, 2]`` (the bounds only where float32's ``tanh`` saturates), with ``med`` the median of the benchmark window's ``rew_i`` values and ``s``
  their robust spread (1.4826 x the median absolute deviation; their standard deviation when
  that is 0, as for sparse rewards). Monotone in ``rew``: above the benchmark a sample is
  weighted more, below it less, never negatively; a sample at the benchmark gets exactly 1
  (the plain DDPG actor loss), and once the team's rewards settle around their benchmark the
  weights centre on 1 (and AW switches off at steady state, DESIGN.md 2.3).

Every mode takes the benchmark as :class:`BenchmarkStats` (``mean``, ``median``, ``scale``),
each a number or a tensor broadcastable to ``rew`` (one value per agent).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

__all__ = [
    "AW_MODES",
    "AW_REWARDS",
    "DEFAULT_AW_MODE",
    "DEFAULT_AW_REWARD",
    "MODE_BOUNDS",
    "BenchmarkStats",
    "adaptive_weights",
    "weight_summary",
]

AWMode = Literal["paper_signed", "one_plus", "robust"]
AWReward = Literal["step", "return_to_go", "episode_return"]
#: The weight formulas (module docstring).
AW_MODES: tuple[str, ...] = ("paper_signed", "one_plus", "robust")
#: The range of each mode's weights: ``weight_summary`` counts the weights at each bound.
MODE_BOUNDS: dict[str, tuple[float, float]] = {
    "paper_signed": (-1.0, 1.0),
    "one_plus": (0.0, 2.0),
    "robust": (0.0, 2.0),
}
#: What ``rew_i`` is (DESIGN.md 2.2): the sampled step's reward, its discounted return-to-go,
#: or its episode's return; the benchmark is always computed on the same scale.
AW_REWARDS: tuple[str, ...] = ("step", "return_to_go", "episode_return")
#: The defaults of :class:`~ace_torchrl.objectives.AdaptiveWeightingLoss` and the runner.
#: Chosen by measurement at 5 seeds (``reports/ablation/``, docs "Results"): in the first
#: ablation no variant beat them for either team against random opponents; in its rerun
#: (2026-12-24) ``one_plus``'s prey do, with a lower hunters' level. ``robust`` is the only
#: mode whose weight means the same thing for any sign of reward.
DEFAULT_AW_MODE: AWMode = "robust"
DEFAULT_AW_REWARD: AWReward = "return_to_go"

_RENAMED = {"paper": "paper_signed", "normalized": "robust"}


def renamed_hint(mode: object) -> str:
    """`` ('paper' was renamed or replaced: use 'paper_signed')`` for a mode's old name, else
    ``""``: the hint every refusal of an AW mode ends with."""
    if isinstance(mode, str) and mode in _RENAMED:
        return f" ({mode!r} was renamed or replaced: use {_RENAMED[mode]!r})"
    return ""


def check_mode(mode: str, name: str = "mode") -> str:
    """``mode`` if it is one of :data:`AW_MODES`; ``ValueError`` naming ``name`` otherwise."""
    if mode in AW_MODES:
        return mode
    raise ValueError(f"{name} must be one of {list(AW_MODES)}, got {mode!r}{renamed_hint(mode)}")


def check_reward(reward: str, name: str = "reward") -> str:
    """``reward`` if it is one of :data:`AW_REWARDS`; ``ValueError`` naming ``name`` otherwise."""
    if reward not in AW_REWARDS:
        raise ValueError(f"{name} must be one of {list(AW_REWARDS)}, got {reward!r}")
    return reward


@dataclass(frozen=True)
class BenchmarkStats:
    """A benchmark window's ``rew_i`` values summarised: their mean, median and robust spread.

    Examples:
        >>> s = BenchmarkStats.of(torch.tensor([0.0, 0.0, 0.0, 10.0]))
        >>> s.mean, s.median, round(s.scale, 3)  # MAD is 0: the standard deviation instead
        (2.5, 0.0, 4.33)
    """

    mean: float | torch.Tensor
    median: float | torch.Tensor
    scale: float | torch.Tensor

    @classmethod
    def of(cls, values: torch.Tensor) -> BenchmarkStats:
        """The statistics of a 1-D tensor of ``rew_i`` values (non-finite ones ignored).

        The medians are ``torch.median``'s: for an even count, the lower of the two middle
        values (not their mean). A benchmark holds thousands of values (``m`` episodes of
        steps), where the two differ by one value's gap.
        """
        v = values.reshape(-1).double()
        v = v[torch.isfinite(v)]
        if v.numel() == 0:
            raise ValueError("a benchmark needs at least one finite value")
        median = v.median()
        scale = 1.4826 * (v - median).abs().median()
        if scale <= 0:
            scale = v.std(unbiased=False)
        return cls(float(v.mean()), float(median), float(scale))


def adaptive_weights(
    reward: torch.Tensor,
    stats: BenchmarkStats,
    mode: AWMode = DEFAULT_AW_MODE,
    *,
    eps: float = 1e-8,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """AW weights of ``rew_i`` values ``reward`` against the benchmark ``stats``.

    Returns ``(weights, redrawn)``: ``redrawn`` marks the entries the ``"paper_signed"`` and
    ``"one_plus"`` rule redrew at random (always False for ``"robust"``). Non-finite rewards
    (e.g. the return-to-go of an episode the collector cut) get weight 1.

    Examples:
        >>> import torch
        >>> stats = BenchmarkStats(mean=1.0, median=1.0, scale=1.0)
        >>> w, _ = adaptive_weights(torch.tensor([3.0, 1.0, -1.0]), stats, "robust")
        >>> [round(v, 3) for v in w.tolist()]
        [1.964, 1.0, 0.036]
        >>> w, redrawn = adaptive_weights(torch.tensor([3.0, 1.0]), stats, "paper_signed")
        >>> [round(v, 3) for v in w.tolist()], redrawn.tolist()
        ([0.5, 0.0], [False, False])
    """
    check_mode(mode)
    reward = reward.float()

    def t(x: float | torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(x, dtype=reward.dtype, device=reward.device)

    finite = torch.isfinite(reward)
    reward = torch.where(finite, reward, 0.0)
    if mode == "robust":
        scale = t(stats.scale).clamp_min(eps)
        w = 1.0 + torch.tanh((reward - t(stats.median)) / scale)
        redrawn = torch.zeros_like(w, dtype=torch.bool)
    else:
        mean = t(stats.mean)
        diff = reward - mean
        denom = reward + mean
        raw = diff / denom
        bad = ~torch.isfinite(raw) | (denom == 0)
        high = (raw > 1) | (bad & (diff > 0))
        low = (raw < -1) | (bad & (diff < 0))
        # drawn where the generator lives (a CPU generator for a CUDA reward too), then moved:
        # the same seed gives the same redraws on every device
        gen_device = generator.device if generator is not None else reward.device
        u = torch.rand(reward.shape, generator=generator, device=gen_device).to(reward.device)
        w = torch.where(bad, torch.zeros_like(raw), raw)
        w = torch.where(high, u, w)
        w = torch.where(low, -u, w)
        redrawn = high | low
        if mode == "one_plus":
            w = 1.0 + w
    return torch.where(finite, w, 1.0), redrawn & finite


def weight_summary(w: torch.Tensor, mode: str, *, tol: float = 0.01) -> dict[str, torch.Tensor]:
    """Quantiles (5%, 50%, 95%) of weights ``w`` and the fractions at each bound of ``mode``.

    A weight is "at" a bound when within ``tol`` of the mode's range (:data:`MODE_BOUNDS`) of
    it. Keys: ``q05``, ``q50``, ``q95``, ``low_frac``, ``high_frac``.

    Examples:
        >>> out = weight_summary(torch.tensor([0.0, 1.0, 1.0, 2.0]), "robust")
        >>> float(out["q50"]), float(out["low_frac"]), float(out["high_frac"])
        (1.0, 0.25, 0.25)
    """
    lo, hi = MODE_BOUNDS[check_mode(mode)]
    margin = tol * (hi - lo)
    flat = w.detach().reshape(-1).float()
    q = torch.quantile(flat, torch.tensor([0.05, 0.5, 0.95], dtype=flat.dtype, device=flat.device))
    return {
        "q05": q[0],
        "q50": q[1],
        "q95": q[2],
        "low_frac": (flat <= lo + margin).float().mean(),
        "high_frac": (flat >= hi - margin).float().mean(),
    }
