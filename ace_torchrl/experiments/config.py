"""The run configuration: one flat dataclass, plain values, checked before any work starts.

Defaults follow the original MADDPG's ``simple_tag`` settings (Lowe et al. 2017,
``openai/maddpg``): 2x64 MLPs, Adam with lr 1e-2, batch 1024, gamma 0.95, tau 0.01, a 1e6
buffer, one update per 100 environment steps, updates from 1024 x 25 transitions on,
gradient norms clipped at 0.5 (here one norm over every agent's actor, one over every
critic; ``openai/maddpg`` clips each variable of each agent on its own). Exploration is
Gaussian noise on the actions, annealed linearly (MADDPG used Gumbel-softmax on discrete
actions; continuous actions need noise).
"""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import json
import math
import os
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ConfigError", "TrainConfig", "schema", "validate"]


class ConfigError(ValueError):
    """A configuration value or combination that cannot run; the message names the field."""


@dataclass
class TrainConfig:
    """Everything one training run needs; ``config.json`` in the run directory is this, resolved.

    Examples:
        >>> cfg = TrainConfig(preset="ablation", method="es", episodes=300)
        >>> cfg.replace(seed=3).seed
        3
        >>> TrainConfig.from_dict(cfg.to_dict()) == cfg
        True
    """

    # --- what to run
    preset: str = "ablation"
    method: str = "ace-d"
    backend: str = "vmas"
    seed: int = 0
    episodes: int | None = None  # None: the preset's; otherwise its schedule is scaled
    num_envs: int = 500  # divides every preset's change episodes, so changes land exactly
    device: str = "cpu"
    max_steps: int = 25
    # the reward: "shaped" (the paper's, MPE's own shaping for both teams) or "sparse"
    # (captures and the prey's boundary penalty only); see ace_torchrl.envs.presets.REWARDS
    reward: str = "shaped"
    # --- MADDPG
    num_cells: tuple[int, ...] = (64, 64)
    share_params: bool = False  # one actor and one critic per team instead of per agent
    lr_actor: float = 1e-2
    lr_critic: float = 1e-2
    gamma: float = 0.95
    tau: float = 0.01
    batch_size: int = 1024
    buffer_size: int = 1_000_000
    update_every: int = 100  # environment steps (transitions) per update
    updates_per_round: int = 1  # updates each time `update_every` steps have been collected
    learning_starts: int = 25_600  # transitions in the buffer before the first update
    max_grad_norm: float = 0.5
    # torch.compile the update's two losses (ace_torchrl.modules.joint_fused): the same
    # losses, 9-13% less time per update at paper scale (no faster end to end), after a
    # compile of 4-33 s (docs/cli.md)
    compile: bool = False
    noise: str = "gaussian"  # or "ou"
    noise_sigma_init: float = 0.9
    noise_sigma_end: float = 0.1
    noise_anneal_fraction: float = 0.5  # of the run's environment steps
    # --- the methods' own knobs
    # (None: the default below; setting one for a method without its mechanism is refused)
    aw_mode: str | None = None  # None: DEFAULT_AW_MODE, see AdaptiveWeightingLoss
    aw_reward: str | None = None  # rew_i: "step", "return_to_go" or "episode_return"
    aw_m: int | None = None  # 100 episodes per benchmark
    aw_max_episodes: int | None = None  # None: no cap (AW may still stop at steady state)
    aw_stop: str | None = None  # "steady": off once both teams' curves settle; "never"
    es_min_window: int | None = None  # None: the batch size
    per_alpha: float | None = None  # 0.6
    per_beta: float | None = None  # 0.4
    # --- logging and evaluation
    logger: str = "csv"  # csv | wandb | tensorboard (metrics.csv is always written)
    wandb_project: str = "ace-torchrl"
    wandb_group: str | None = None
    # deterministic evaluation (both teams trained, no noise) every `eval_every` episodes,
    # in the phase just played: the curve the metrics read. 0: none. It must be a multiple of
    # num_envs and divide every phase's length, so that every point lands exactly.
    eval_every: int = 500
    eval_episodes: int = 500  # episodes (parallel worlds) per evaluation point
    # None: runs/<preset>/<method>/seed<seed>. A Path is taken too (annotated str, as the
    # schema resumed runs compare against was written)
    run_dir: str | None = None
    checkpoint_every: int = 5000  # episodes between checkpoints (0: only at the end)
    keep_checkpoints: bool = True  # False: delete them once the run has finished
    progress: bool = True
    # scenario options handed to make_tag_env, over the preset's (e.g. {"mpe_faithful": false})
    env_options: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------------- conversion
    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["num_cells"] = list(self.num_cells)
        if isinstance(self.run_dir, os.PathLike):  # config.json holds a string
            out["run_dir"] = os.fspath(self.run_dir)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        if not isinstance(data, Mapping):
            raise ConfigError(f"a config is an object of fields, got a {type(data).__name__}")
        data = dict(data)
        check_keys(data)
        if "num_cells" in data:
            if not isinstance(data["num_cells"], list | tuple):  # validate() checks each width
                raise ConfigError(f"num_cells={data['num_cells']!r} is not allowed: a list of ints")
            data["num_cells"] = tuple(data["num_cells"])
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


FIELDS = {f.name: f for f in dataclasses.fields(TrainConfig)}


def schema() -> dict[str, str]:
    """Every config field and its type, as written into ``config.json`` for resume checks."""
    hints = typing.get_type_hints(TrainConfig)
    return {name: str(hints[name]) for name in FIELDS}


def schema_difference(saved: Mapping[str, str]) -> list[str]:
    """How a saved schema differs from this code's, as readable lines (empty: the same)."""
    current = schema()
    lines = [f"field {k!r} is new in this version" for k in current if k not in saved]
    lines += [f"field {k!r} no longer exists" for k in saved if k not in current]
    lines += [
        f"field {k!r} changed type ({saved[k]} -> {current[k]})"
        for k in current
        if k in saved and saved[k] != current[k]
    ]
    return lines


def check_keys(data: Mapping[str, Any]) -> None:
    """Refuse unknown keys, with a "did you mean" for near misses."""
    for key in data:
        if key not in FIELDS:
            near = difflib.get_close_matches(key, FIELDS, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            raise ConfigError(f"unknown config key {key!r}{hint}")


def _require(ok: bool, name: str, value: Any, allowed: str) -> None:
    if not ok:
        raise ConfigError(f"{name}={value!r} is not allowed: {allowed}")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


#: characters wandb refuses in a project name
_WANDB_FORBIDDEN = "/\\#?%:"
#: Fields that do not change what a run computes: a rerun may give them other values.
BOOKKEEPING_FIELDS = frozenset(
    {"run_dir", "progress", "logger", "wandb_project", "wandb_group", "keep_checkpoints"}
)
#: Those a resume may set anew (``Run.resume(..., bookkeeping=)``): all but where it is.
RESUME_BOOKKEEPING = BOOKKEEPING_FIELDS - {"run_dir"}
#: the evaluation env's seed is the run's plus this; env seeds (numpy's) are under 2**32
EVAL_SEED_OFFSET = 10_000
MAX_SEED = 2**32 - 1 - EVAL_SEED_OFFSET


def _is_num(v: Any) -> bool:
    """A finite int or float (not a bool): ``inf`` and ``nan`` are refused with the field."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _or_default(cfg: TrainConfig, default: dict[str, Any]) -> dict[str, Any]:
    """``default``'s fields of ``cfg``, each ``None`` read as its default there."""
    return {k: d if getattr(cfg, k) is None else getattr(cfg, k) for k, d in default.items()}


def aw_settings(cfg: TrainConfig) -> dict[str, Any]:
    """AW's fields, each ``None`` read as the default it stands for (as ``Run`` reads them).

    Examples:
        >>> aw_settings(TrainConfig(aw_mode="one_plus"))
        {'aw_mode': 'one_plus', 'aw_reward': 'return_to_go', 'aw_m': 100, 'aw_stop': 'steady'}
    """
    from ace_torchrl.objectives import DEFAULT_AW_MODE, DEFAULT_AW_REWARD

    default = {
        "aw_mode": DEFAULT_AW_MODE,
        "aw_reward": DEFAULT_AW_REWARD,
        "aw_m": 100,
        "aw_stop": "steady",
    }
    return _or_default(cfg, default)


def buffer_settings(cfg: TrainConfig) -> dict[str, Any]:
    """The replay fields, each ``None`` read as the default it stands for (as ``Run`` reads
    them): ``es_min_window`` the batch size, ``per_alpha`` 0.6, ``per_beta`` 0.4.

    Examples:
        >>> buffer_settings(TrainConfig(batch_size=256, per_beta=0.5))
        {'es_min_window': 256, 'per_alpha': 0.6, 'per_beta': 0.5}
    """
    default = {"es_min_window": cfg.batch_size, "per_alpha": 0.6, "per_beta": 0.4}
    return _or_default(cfg, default)


def check_here(cfg: TrainConfig) -> None:
    """What this process needs to train ``cfg``, beyond a valid config (``ConfigError``
    else): the CUDA device it names, torchrl's C++ extension for prioritized replay. ``Run``
    checks it before it writes anything, and a local sweep before it starts any run; a sweep
    that only skips finished runs, or runs them on Ray's workers, needs nothing here."""
    from ace_torchrl import compat
    from ace_torchrl.envs.factory import _check_device
    from ace_torchrl.experiments.methods import METHODS

    try:
        _check_device(cfg.device)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if METHODS[cfg.method].sampler == "per" and not compat.HAS_TORCHRL_EXTENSION:
        raise ConfigError(
            f"method={cfg.method!r} uses prioritized replay, which needs torchrl's C++ "
            "extension, and it does not load with this torch (docs/install.md)"
        )


def validate(cfg: TrainConfig) -> None:
    """Check every field's type and range, and the names it refers to; ``ConfigError`` else."""
    from ace_torchrl.envs import BACKENDS, PRESETS
    from ace_torchrl.envs.factory import ENV_OPTIONS
    from ace_torchrl.envs.presets import REWARDS
    from ace_torchrl.experiments.methods import METHODS
    from ace_torchrl.experiments.recording import LOGGERS
    from ace_torchrl.objectives import AW_MODES, AW_REWARDS
    from ace_torchrl.objectives.weights import renamed_hint

    _require(cfg.preset in PRESETS, "preset", cfg.preset, f"one of {sorted(PRESETS)}")
    _require(cfg.method in METHODS, "method", cfg.method, f"one of {sorted(METHODS)}")
    _require(cfg.backend in BACKENDS, "backend", cfg.backend, f"one of {list(BACKENDS)}")
    _require(cfg.reward in REWARDS, "reward", cfg.reward, f"one of {list(REWARDS)}")
    _require(
        _is_int(cfg.seed) and 0 <= cfg.seed <= MAX_SEED,
        "seed",
        cfg.seed,
        f"an int from 0 to {MAX_SEED} (the evaluation worlds' seed, seed + {EVAL_SEED_OFFSET},"
        " must stay under 2**32)",
    )
    if cfg.episodes is not None:
        _require(
            _is_int(cfg.episodes) and cfg.episodes >= 1,
            "episodes",
            cfg.episodes,
            "an int >= 1 or None",
        )
        changes = len(PRESETS[cfg.preset].schedule.change_episodes)
        _require(
            cfg.episodes > changes,
            "episodes",
            cfg.episodes,
            f"more than the preset's {changes} change(s), so that every phase gets episodes",
        )
    for name in (
        "num_envs",
        "max_steps",
        "batch_size",
        "buffer_size",
        "update_every",
        "updates_per_round",
        "eval_episodes",
    ):
        value = getattr(cfg, name)
        _require(_is_int(value) and value >= 1, name, value, "an int >= 1")
    for name in ("learning_starts", "eval_every", "checkpoint_every"):
        value = getattr(cfg, name)
        _require(_is_int(value) and value >= 0, name, value, "an int >= 0")
    for name in ("aw_m", "aw_max_episodes", "es_min_window"):
        value = getattr(cfg, name)
        _require(
            value is None or (_is_int(value) and value >= 1), name, value, "an int >= 1 or None"
        )
    _require(
        isinstance(cfg.num_cells, tuple)
        and len(cfg.num_cells) >= 1
        and all(_is_int(c) and c >= 1 for c in cfg.num_cells),
        "num_cells",
        cfg.num_cells,
        "a non-empty list of ints >= 1",
    )
    for name in ("lr_actor", "lr_critic"):
        value = getattr(cfg, name)
        _require(_is_num(value) and value > 0, name, value, "a finite number > 0")
    _require(_is_num(cfg.gamma) and 0 < cfg.gamma <= 1, "gamma", cfg.gamma, "a number in (0, 1]")
    _require(_is_num(cfg.tau) and 0 < cfg.tau <= 1, "tau", cfg.tau, "a number in (0, 1]")
    _require(
        _is_num(cfg.max_grad_norm) and cfg.max_grad_norm >= 0,
        "max_grad_norm",
        cfg.max_grad_norm,
        "a finite number >= 0 (0: no clipping)",
    )
    _require(
        cfg.batch_size <= cfg.buffer_size,
        "batch_size",
        cfg.batch_size,
        f"at most buffer_size={cfg.buffer_size}",
    )
    _require(
        cfg.learning_starts <= cfg.buffer_size,
        "learning_starts",
        cfg.learning_starts,
        f"at most buffer_size={cfg.buffer_size} (the buffer never holds more: no update would run)",
    )
    _require(
        cfg.es_min_window is None or cfg.es_min_window < cfg.buffer_size,
        "es_min_window",
        cfg.es_min_window,
        f"None or less than buffer_size={cfg.buffer_size} (a window holds at most "
        f"{cfg.buffer_size - 1}, as screening ends once every slot is rewritten: every update "
        "after a change would be skipped until screening ends)",
    )
    _require(
        isinstance(cfg.wandb_project, str)
        and 0 < len(cfg.wandb_project) <= 128
        and not set(cfg.wandb_project) & set(_WANDB_FORBIDDEN),
        "wandb_project",
        cfg.wandb_project,
        f"a name of 1-128 characters without any of {_WANDB_FORBIDDEN!r} (wandb's rule)",
    )
    _require(
        cfg.wandb_group is None
        or (isinstance(cfg.wandb_group, str) and len(cfg.wandb_group) <= 128),
        "wandb_group",
        cfg.wandb_group,
        "None or a name of at most 128 characters",
    )
    _require(cfg.noise in ("gaussian", "ou"), "noise", cfg.noise, "'gaussian' or 'ou'")
    for name in ("noise_sigma_init", "noise_sigma_end"):
        value = getattr(cfg, name)
        _require(_is_num(value) and value >= 0, name, value, "a finite number >= 0")
    _require(
        cfg.noise_sigma_end <= cfg.noise_sigma_init,
        "noise_sigma_end",
        cfg.noise_sigma_end,
        f"at most noise_sigma_init={cfg.noise_sigma_init} (the noise anneals down, or stays)",
    )
    _require(
        _is_num(cfg.noise_anneal_fraction) and 0 < cfg.noise_anneal_fraction <= 1,
        "noise_anneal_fraction",
        cfg.noise_anneal_fraction,
        "a number in (0, 1]",
    )
    _require(
        cfg.aw_mode is None or cfg.aw_mode in AW_MODES,
        "aw_mode",
        cfg.aw_mode,
        f"one of {list(AW_MODES)} or None{renamed_hint(cfg.aw_mode)}",
    )
    _require(
        cfg.aw_reward is None or cfg.aw_reward in AW_REWARDS,
        "aw_reward",
        cfg.aw_reward,
        f"one of {list(AW_REWARDS)} or None",
    )
    _require(
        cfg.aw_stop in (None, "steady", "never"),
        "aw_stop",
        cfg.aw_stop,
        "'steady', 'never' or None",
    )
    _require(
        cfg.per_alpha is None or (_is_num(cfg.per_alpha) and cfg.per_alpha >= 0),
        "per_alpha",
        cfg.per_alpha,
        "a number >= 0 or None",
    )
    _require(
        cfg.per_beta is None or (_is_num(cfg.per_beta) and 0 <= cfg.per_beta <= 1),
        "per_beta",
        cfg.per_beta,
        "a number in [0, 1] or None",
    )
    method = METHODS[cfg.method]
    _require(
        method.sampler != "screened"
        or cfg.es_min_window is not None
        or cfg.batch_size < cfg.buffer_size,
        "batch_size",
        cfg.batch_size,
        f"less than buffer_size={cfg.buffer_size} for method {cfg.method!r} (Experience "
        "Screening's window, which must hold a batch, holds at most buffer_size - 1)",
    )
    mechanisms = (
        (
            "Adaptive Weighting",
            ("aw_mode", "aw_reward", "aw_m", "aw_max_episodes", "aw_stop"),
            lambda m: m.adaptive_weighting,
        ),
        ("Experience Screening", ("es_min_window",), lambda m: m.sampler == "screened"),
        ("prioritized replay", ("per_alpha", "per_beta"), lambda m: m.sampler == "per"),
    )
    for what, names, uses in mechanisms:
        for name in names:
            value = getattr(cfg, name)
            if value is not None and not uses(method):
                users = sorted(m.name for m in METHODS.values() if uses(m))
                raise ConfigError(
                    f"{name}={value!r} is a {what} option, but method {cfg.method!r} has no "
                    f"{what}; methods with it: {users}"
                )
    _require(cfg.logger in LOGGERS, "logger", cfg.logger, f"one of {list(LOGGERS)}")
    if cfg.logger == "tensorboard":
        import importlib.util

        if importlib.util.find_spec("tensorboard") is None:
            raise ConfigError(
                "logger='tensorboard' needs the tensorboard package: pip install tensorboard"
            )
    _require(
        isinstance(cfg.device, str) and re.fullmatch(r"cpu|cuda(:\d+)?", cfg.device) is not None,
        "device",
        cfg.device,
        "'cpu', 'cuda' or 'cuda:N'",
    )
    _require(
        cfg.run_dir is None
        or (isinstance(cfg.run_dir, str | os.PathLike) and _fspath_str(cfg.run_dir) != ""),
        "run_dir",
        cfg.run_dir,
        "None (runs/<preset>/<method>/seed<seed>) or a non-empty path",
    )
    _check_episode_grid(cfg, PRESETS[cfg.preset])
    for name in ("progress", "keep_checkpoints", "share_params", "compile"):
        value = getattr(cfg, name)
        _require(isinstance(value, bool), name, value, "true or false")
    _require(isinstance(cfg.env_options, dict), "env_options", cfg.env_options, "a dict")
    allowed = ENV_OPTIONS[cfg.backend]
    unknown = sorted(set(cfg.env_options) - allowed)
    why = (
        f"{unknown} are not {cfg.backend} options (num_envs, seed, device, max_steps are the run's)"
    )
    _require(not unknown, "env_options", cfg.env_options, f"{why}; it takes {sorted(allowed)}")


def _fspath_str(path: str | os.PathLike) -> str | None:
    """``path`` as a string, or ``None`` for a bytes path."""
    out = os.fspath(path)
    return out if isinstance(out, str) else None


def _check_episode_grid(cfg: TrainConfig, preset: Any) -> None:
    """Episodes come ``num_envs`` at a time: the run's length, every change and every
    evaluation point must land on that grid, or the run is refused before it starts."""
    schedule = preset.schedule if cfg.episodes is None else preset.schedule.scaled(cfg.episodes)
    n = cfg.num_envs
    if schedule.num_episodes % n:
        raise ConfigError(
            f"episodes={schedule.num_episodes} is not a multiple of num_envs={n}: episodes "
            f"come num_envs at a time; use a multiple of {n} (e.g. "
            f"{max(n, schedule.num_episodes // n * n)}) or change num_envs"
        )
    for change in schedule.change_episodes:
        if change % n:
            raise ConfigError(
                f"the change at episode {change} (preset {cfg.preset!r} over "
                f"{schedule.num_episodes} episodes) is not a multiple of num_envs={n}, so it "
                f"could not fire at its episode; choose episodes or num_envs so that every "
                f"change is a multiple of num_envs"
            )
    if cfg.eval_every:
        if cfg.eval_every % n:
            raise ConfigError(
                f"eval_every={cfg.eval_every} is not a multiple of num_envs={n}: evaluation "
                f"points would not land on their episodes"
            )
        bounds = (0, *schedule.change_episodes, schedule.num_episodes)
        for lo, hi in itertools.pairwise(bounds):
            if (hi - lo) % cfg.eval_every:
                raise ConfigError(
                    f"eval_every={cfg.eval_every} does not divide the segment of episodes "
                    f"{lo}-{hi} ({hi - lo} episodes); choose a divisor of every phase's length "
                    f"or eval_every=0"
                )
