"""The methods the paper compares, each a small declaration of what happens at a change.

A method picks a sampler, whether the actor loss is adaptively weighted, and the actions the
runner takes when the environment changes. Adding one is one entry::

    register(Method("es-reset-noise", "ES, exploration noise restarted",
                    sampler="screened", on_change=("mark_change", "reset_noise")))

Change actions (the runner implements each):

* ``mark_change``: Experience Screening starts (``ScreenedReplayBuffer.mark_change``).
* ``aw_on_change``: Adaptive Weighting switches on, its benchmark restarts.
* ``reset_buffer``: the replay buffer is emptied.
* ``reset_networks``: actors, critics and their targets are re-initialised.
* ``reset_optimizers``: fresh Adam states.
* ``reset_noise``: the exploration noise anneals again from its initial scale.

``trigger="detector"`` runs the actions when a change detector (Page-Hinkley on the teams'
per-batch returns, :class:`~ace_torchrl.metrics.PageHinkley`) raises an alarm instead of
when the schedule changes the environment (``ace-d-auto``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

__all__ = [
    "CHANGE_ACTIONS",
    "METHODS",
    "RESOLVED_RECORDS",
    "Method",
    "check_settings_held",
    "get_method",
    "method_settings",
    "register",
    "settings_moved",
    "unread_options",
]

CHANGE_ACTIONS: tuple[str, ...] = (
    "mark_change",
    "aw_on_change",
    "reset_buffer",
    "reset_networks",
    "reset_optimizers",
    "reset_noise",
)


@dataclass(frozen=True)
class Method:
    """A training method: sampler, loss and what to do at an environment change.

    Examples:
        >>> get_method("ace-d").on_change
        ('mark_change', 'aw_on_change')
        >>> get_method("ma-s").sampler
        'uniform'
    """

    name: str
    description: str
    sampler: Literal["uniform", "screened", "per"] = "uniform"
    adaptive_weighting: bool = False
    on_change: tuple[str, ...] = ()
    #: what runs ``on_change``: the environment's schedule, or a change detector on the
    #: teams' returns (the learner is not told the schedule)
    trigger: Literal["schedule", "detector"] = "schedule"

    def __post_init__(self) -> None:
        if self.sampler not in ("uniform", "screened", "per"):
            raise ValueError(
                f"sampler must be 'uniform', 'screened' or 'per', got {self.sampler!r}"
            )
        unknown = set(self.on_change) - set(CHANGE_ACTIONS)
        if unknown:
            raise ValueError(
                f"unknown change action(s) {sorted(unknown)}; allowed {list(CHANGE_ACTIONS)}"
            )
        if "mark_change" in self.on_change and self.sampler != "screened":
            raise ValueError("mark_change needs sampler='screened'")
        if "aw_on_change" in self.on_change and not self.adaptive_weighting:
            raise ValueError("aw_on_change needs adaptive_weighting=True")
        if self.trigger not in ("schedule", "detector"):
            raise ValueError(f"trigger must be 'schedule' or 'detector', got {self.trigger!r}")


METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add ``method`` to :data:`METHODS` (its name must be new)."""
    if method.name in METHODS:
        raise ValueError(f"a method called {method.name!r} is already registered")
    METHODS[method.name] = method
    return method


def get_method(name: str) -> Method:
    """The method called ``name``; ``ValueError`` listing the known ones otherwise."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {name!r}") from None


def unread_options(method: Method | None, fields: Any) -> set[str]:
    """Which of ``fields`` (option names) ``method`` does not read: AW's without AW, ES's
    window without screening, PER's exponents without PER (none for an unknown method)."""
    if method is None:
        return set()
    unread = set()
    if not method.adaptive_weighting:
        unread |= {k for k in fields if k.startswith("aw_")}
    if method.sampler != "screened":
        unread.add("es_min_window")
    if method.sampler != "per":
        unread |= {"per_alpha", "per_beta"}
    return unread & set(fields)


def method_settings(cfg: Any) -> dict[str, Any]:
    """The options ``cfg``'s method reads, each ``None`` resolved as ``Run`` reads it (by
    ``aw_settings`` and ``buffer_settings``): what a run's ``config.json`` records as
    ``resolved_settings``, so that its record says what ran whatever a later default is.

    Examples:
        >>> from ace_torchrl.experiments import TrainConfig
        >>> method_settings(TrainConfig(method="es", batch_size=256))
        {'es_min_window': 256}
        >>> method_settings(TrainConfig(method="ma-d"))
        {}
    """
    from ace_torchrl.experiments.config import aw_settings, buffer_settings

    out = {**aw_settings(cfg), **buffer_settings(cfg)}
    unread = unread_options(METHODS.get(cfg.method), out)
    return {k: v for k, v in out.items() if k not in unread}


#: What a run's ``config.json`` holds besides its config's fields: the config schema, and
#: what the run resolved (its schedule, the options its method read).
RESOLVED_RECORDS: tuple[str, ...] = ("schema", "resolved_schedule", "resolved_settings")


def settings_moved(saved: dict[str, Any], cfg: Any, skip: Any = ()) -> str:
    """Where ``cfg`` resolves an option otherwise than the run of ``saved`` (its
    ``config.json``) recorded reading it, a default changed since, as ``field: ran X, now
    read as Y`` (empty where none, or for a record from before ``resolved_settings``);
    fields in ``skip`` are left out."""
    recorded = saved.get("resolved_settings")
    if not isinstance(recorded, dict):
        return ""
    now = method_settings(cfg)
    return ", ".join(
        f"{k}: ran {v!r}, now read as {now[k]!r}"
        for k, v in sorted(recorded.items())
        if k in now and now[k] != v and k not in skip
    )


def check_settings_held(saved: dict[str, Any], cfg: Any, run_dir: Any) -> None:
    """Refuse (``ConfigError``) to go on with the run in ``run_dir``, whose ``config.json``
    is ``saved`` and reads as ``cfg`` here, where this version resolves one of the options
    its method read otherwise (:func:`settings_moved`): resumed, it would go on computing
    another method than it began with."""
    moved = settings_moved(saved, cfg)
    if moved:
        from ace_torchrl.experiments.config import ConfigError

        raise ConfigError(
            f"the run in {str(run_dir)!r} read its options otherwise than this version reads "
            f"its config.json ({moved}): a default changed since it started; resume it with "
            "the version that started it, or train it again"
        )


for _m in (
    Method(
        "ma-s",
        "MADDPG retrained from scratch at each change: fresh networks, optimisers, buffer, noise",
        on_change=("reset_networks", "reset_optimizers", "reset_buffer", "reset_noise"),
    ),
    Method("ma-d", "MADDPG that simply continues"),
    Method("es", "MADDPG + Experience Screening", sampler="screened", on_change=("mark_change",)),
    Method(
        "aw",
        "MADDPG + Adaptive Weighting",
        adaptive_weighting=True,
        on_change=("aw_on_change",),
    ),
    Method(
        "ace-d",
        "ACE-D: MADDPG + Experience Screening + Adaptive Weighting",
        sampler="screened",
        adaptive_weighting=True,
        on_change=("mark_change", "aw_on_change"),
    ),
    Method(
        "ace-d-auto",
        "ACE-D triggered by a Page-Hinkley change detector on the teams' returns",
        sampler="screened",
        adaptive_weighting=True,
        on_change=("mark_change", "aw_on_change"),
        trigger="detector",
    ),
    Method("per", "MADDPG with TorchRL's PrioritizedSampler, continuing", sampler="per"),
    Method(
        "reset-buffer", "MADDPG that empties its buffer at a change", on_change=("reset_buffer",)
    ),
    Method(
        "reset-nets",
        "MADDPG that re-initialises its networks at a change, keeping its buffer",
        on_change=("reset_networks", "reset_optimizers"),
    ),
):
    register(_m)
