"""ACE-D as a BenchMARL algorithm: MADDPG with Experience Screening and Adaptive Weighting.

:class:`MaddpgAce` is BenchMARL's own :class:`~benchmarl.algorithms.Maddpg` with two
changes, each switchable: each group's replay buffer is a
:class:`~ace_torchrl.data.ScreenedReplayBuffer` (ES) and each group's loss is BenchMARL's
``DDPGLoss`` wrapped in :class:`~ace_torchrl.objectives.AdaptiveWeightingLoss` (AW). With
both off it is exactly BenchMARL's MADDPG (the paper's MA-D). The environment changes are
fired by :class:`~ace_torchrl.integrations.benchmarl.EnvChangeCallback`, which tells the
buffers and the losses.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from benchmarl.algorithms import Maddpg, MaddpgConfig
from benchmarl.algorithms.common import Algorithm
from tensordict.nn import TensorDictModule
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, Transform
from torchrl.objectives import LossModule

from ace_torchrl.data import ScreenedReplayBuffer
from ace_torchrl.objectives import (
    AW_MODES,
    AW_REWARDS,
    DEFAULT_AW_MODE,
    DEFAULT_AW_REWARD,
    REWARD_KEYS,
    AdaptiveWeightingLoss,
    RewardBenchmark,
)

__all__ = ["AW_STOPS", "MaddpgAce", "MaddpgAceConfig", "check_screening", "group_seed"]

#: when a group's AW switches off before ``aw_max_duration`` (see :class:`MaddpgAce`)
AW_STOPS = ("steady", "never")


def check_screening(algorithm: Any, experiment_config: Any, *, has_rnn: bool) -> None:
    """Refuse (``ValueError``) ES settings that BenchMARL cannot run: with prioritized replay
    or an RNN model, or a window no batch can fill. ``algorithm`` is a ``MaddpgAce`` or its
    config (``screening``, ``min_window``, ``on_policy``); :class:`AceBenchmark` checks every
    config with it before any experiment trains."""
    if not algorithm.screening:
        return
    on_policy = algorithm.on_policy() if callable(algorithm.on_policy) else algorithm.on_policy
    if experiment_config.off_policy_use_prioritized_replay_buffer:
        raise ValueError(
            "maddpg_ace: screening=true replaces the sampler, so it cannot be combined "
            "with experiment.off_policy_use_prioritized_replay_buffer=true"
        )
    if has_rnn:
        raise ValueError("maddpg_ace: screening=true does not support RNN models")
    window = algorithm.min_window or experiment_config.train_minibatch_size(on_policy)
    frames = experiment_config.collected_frames_per_batch(on_policy)
    if frames < window:
        raise ValueError(
            f"maddpg_ace: after a change the ES window holds one batch of "
            f"experiment.off_policy_collected_frames_per_batch={frames} transitions, "
            f"fewer than min_window={window} (default: off_policy_train_batch_size), "
            "and BenchMARL cannot skip the update: lower min_window or collect more"
        )


class MaddpgAce(Maddpg):
    """BenchMARL's MADDPG with Experience Screening and Adaptive Weighting (ACE-D).

    Args:
        screening: give each group a :class:`~ace_torchrl.data.ScreenedReplayBuffer`.
        min_window: ES updates wait until the window holds this many transitions (``None``:
            one minibatch, ``off_policy_train_batch_size``). BenchMARL cannot skip an update,
            so ``off_policy_collected_frames_per_batch`` must be at least this.
        adaptive_weighting: wrap each group's ``DDPGLoss`` in
            :class:`~ace_torchrl.objectives.AdaptiveWeightingLoss`.
        aw_mode: one of :data:`~ace_torchrl.objectives.AW_MODES`.
        aw_reward: the ``rew_i`` AW weighs by, one of :data:`~ace_torchrl.objectives.AW_REWARDS`.
        aw_m: episodes per benchmark refresh (the paper's ``m``).
        aw_max_duration: AW switches off at the latest this many episodes after a change
            (``None``: no limit).
        aw_stop: ``"steady"``: each group's AW switches off once its team's episode-reward
            curve has settled since the change (:class:`~ace_torchrl.metrics.OnlineSteadyState`,
            fed by :class:`~ace_torchrl.integrations.benchmarl.EnvChangeCallback`, the
            runner's detector; the runner has one AW loss for both teams and switches it off
            once both curves have settled, here each group's is its own); ``"never"``: only
            ``aw_max_duration`` or the next change ends it.
        **kwargs: BenchMARL's MADDPG options and ``experiment``.

    BenchMARL builds it from its config, inside an ``Experiment``
    (``examples/benchmarl_ace.py`` is a complete run).

    Examples:
        >>> MaddpgAceConfig.associated_class() is MaddpgAce
        True
        >>> MaddpgAceConfig(screening=False, adaptive_weighting=False).on_policy()  # MA-D
        False
    """

    def __init__(
        self,
        screening: bool,
        min_window: int | None,
        adaptive_weighting: bool,
        aw_mode: str,
        aw_reward: str,
        aw_m: int,
        aw_max_duration: int | None,
        aw_stop: str = "steady",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.screening = screening
        self.min_window = min_window
        self.adaptive_weighting = adaptive_weighting
        self.aw_mode = aw_mode
        self.aw_reward = aw_reward
        self.aw_m = aw_m
        self.aw_max_duration = aw_max_duration
        self.aw_stop = aw_stop
        self._check()

    def _check(self) -> None:
        _check_options(self)
        self._warn_without_changes()
        check_screening(self, self.experiment_config, has_rnn=self.has_rnn)

    def _warn_without_changes(self) -> None:
        """A dynamic ``ace/<preset>`` task changes only through :class:`EnvChangeCallback`;
        without it the run is static and ES and AW never switch on. BenchMARL's
        ``Benchmark`` cannot pass callbacks, so this is easy to miss: say so."""
        from ace_torchrl.integrations.benchmarl.callback import EnvChangeCallback
        from ace_torchrl.integrations.benchmarl.task import AceTagClass

        experiment = self.experiment
        if not isinstance(getattr(experiment, "task", None), AceTagClass):
            return
        if not any(isinstance(c, EnvChangeCallback) for c in experiment.callbacks):
            warnings.warn(
                f"maddpg_ace: the task {experiment.task.name.lower()!r} changes only through "
                "EnvChangeCallback, and this experiment has none: its environment never "
                "changes, and Experience Screening and Adaptive Weighting never start. Pass "
                "Experiment(..., callbacks=[EnvChangeCallback()]) (BenchMARL's Benchmark "
                "cannot; `python -m ace_torchrl.integrations.benchmarl` adds it).",
                stacklevel=3,
            )

    # ------------------------------------------------------------------- buffers
    def get_replay_buffer(
        self, group: str, transforms: list[Transform] | None = None
    ) -> ReplayBuffer:
        if not self.screening:
            return super().get_replay_buffer(group, transforms)
        cfg = self.experiment_config
        size = cfg.replay_buffer_memory_size(self.on_policy)
        if self.buffer_device == "disk":
            storage = LazyMemmapStorage(
                size,
                device=self.device,
                scratch_dir=self.experiment.folder_name / f"buffer_{group}",
            )
        else:
            storage = LazyTensorStorage(size, device=self.buffer_device)
        return ScreenedReplayBuffer(
            storage=storage,
            batch_size=cfg.train_minibatch_size(self.on_policy),
            min_window=self.min_window,
            transform=Compose(*transforms) if transforms else None,
        )

    # --------------------------------------------------------------------- losses
    def _get_loss(
        self, group: str, policy_for_loss: TensorDictModule, continuous: bool
    ) -> tuple[LossModule, bool]:
        loss, use_target = super()._get_loss(group, policy_for_loss, continuous)
        if not self.adaptive_weighting:
            return loss, use_target
        aw = AdaptiveWeightingLoss(
            loss,
            mode=self.aw_mode,
            benchmark=RewardBenchmark(self.aw_m, reward=self.aw_reward),
            max_duration=self.aw_max_duration,
            seed=group_seed(self.experiment.seed, list(self.group_map).index(group)),
        )
        aw.set_keys(reward=(group, REWARD_KEYS[self.aw_reward]))
        return aw, use_target


def _check_options(options: Any) -> None:
    """``maddpg_ace``'s own options, on its config or on the algorithm built from it (a
    config's attribute may have been set after it was built)."""
    if options.aw_mode not in AW_MODES:
        raise ValueError(f"maddpg_ace: aw_mode must be one of {AW_MODES}, got {options.aw_mode!r}")
    if options.aw_reward not in AW_REWARDS:
        raise ValueError(
            f"maddpg_ace: aw_reward must be one of {AW_REWARDS}, got {options.aw_reward!r}"
        )
    if options.aw_stop not in AW_STOPS:
        raise ValueError(f"maddpg_ace: aw_stop must be one of {AW_STOPS}, got {options.aw_stop!r}")
    for name in ("screening", "adaptive_weighting"):  # a string "false" is truthy: on
        if not isinstance(getattr(options, name), bool):
            raise ValueError(
                f"maddpg_ace: {name} must be true or false, got {getattr(options, name)!r}"
            )
    for name in ("aw_m", "min_window", "aw_max_duration"):
        value = getattr(options, name)
        if value is None and name != "aw_m":
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"maddpg_ace: {name} must be an int >= 1, got {value!r}")


def group_seed(seed: int, index: int) -> int:
    """The AW seed of the ``index``-th group of an experiment seeded ``seed``: independent
    streams per group (numpy's ``SeedSequence``), so two groups' redraws are not the same
    draws, and every seed's streams differ from every other seed's.

    Examples:
        >>> group_seed(0, 0) == group_seed(0, 0), group_seed(0, 0) == group_seed(0, 1)
        (True, False)
    """
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


@dataclass
class MaddpgAceConfig(MaddpgConfig):
    """Configuration of :class:`MaddpgAce` (``algorithm=maddpg_ace``; yaml in ``conf/algorithm``).

    The MADDPG fields are BenchMARL's; the ES and AW fields are :class:`MaddpgAce`'s
    arguments. Unknown fields are refused by BenchMARL/hydra; bad values here, naming the
    field.

    Examples:
        >>> cfg = MaddpgAceConfig.get_from_yaml()
        >>> cfg.screening, cfg.adaptive_weighting, cfg.aw_mode
        (True, True, 'robust')
        >>> MaddpgAceConfig(**{**cfg.__dict__, "aw_mode": "bold"})
        Traceback (most recent call last):
        ...
        ValueError: maddpg_ace: aw_mode must be one of ('paper_signed', 'one_plus', 'robust'), got 'bold'
    """

    share_param_critic: bool = True
    loss_function: str = "l2"
    delay_value: bool = True
    use_tanh_mapping: bool = True
    screening: bool = True
    min_window: int | None = None
    adaptive_weighting: bool = True
    aw_mode: str = DEFAULT_AW_MODE
    aw_reward: str = DEFAULT_AW_REWARD
    aw_m: int = 100
    aw_max_duration: int | None = None
    aw_stop: str = "steady"

    def __post_init__(self) -> None:
        _check_options(self)

    @classmethod
    def get_from_yaml(cls, path: str | None = None) -> MaddpgAceConfig:
        """The config from ``path`` (default: this package's ``conf/algorithm/maddpg_ace.yaml``)."""
        from benchmarl.utils import _read_yaml_config

        from ace_torchrl.integrations.benchmarl.registry import CONF_DIR

        return cls(**_read_yaml_config(str(path or CONF_DIR / "algorithm" / "maddpg_ace.yaml")))

    @staticmethod
    def associated_class() -> type[Algorithm]:
        return MaddpgAce
