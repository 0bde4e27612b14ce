"""The environment-change hook: fires the scheduled changes of a dynamic environment.

:class:`EnvChangeHook` counts completed episodes and, when the count reaches a change of the
:class:`~ace_torchrl.envs.ChangeSchedule`, switches the environment's phase, tells whoever
listens (the replay buffer's ``mark_change``, the AW loss's ``on_change``, the resets of
MA-S, a logger...) and records the event. Trigger logic in the style of Stable-Baselines3's
``EveryNTimesteps``; state and registration as TorchRL's ``TrainerHookBase``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from numbers import Integral
from typing import Any

from tensordict import TensorDictBase
from torchrl.collectors import MultiCollector
from torchrl.envs import EnvBase, SerialEnv, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.trainers import TrainerHookBase

from ace_torchrl.envs.phases import ChangeSchedule

__all__ = ["EnvChangeHook"]

ChangeCallback = Callable[[int, int], None]  # (new phase index, episodes so far)
_MIXED = object()  # the workers of a batched env disagree
_UNASKED = object()  # a started ParallelEnv: its workers are not asked (see _read)


def _base(env: Any) -> Any:
    """``env`` without its ``TransformedEnv`` wrappers."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _batched(env: Any) -> BatchedEnvBase | None:
    """The TorchRL batched env (``SerialEnv``, ``ParallelEnv``) ``env`` is or wraps."""
    env = _base(env)
    return env if isinstance(env, BatchedEnvBase) else None


def _read(env: Any, name: str) -> Any:
    """``env.<name>``, or ``None`` where it has none. Of a ``SerialEnv``, which answers with
    one value per worker: the value they share, ``_MIXED`` where they differ, ``None`` while
    it is not started (its workers do not exist until then). A started ``ParallelEnv`` is not
    asked (``_UNASKED``): a worker process that lacks the attribute dies answering."""
    base = _batched(env)
    if base is None:
        return getattr(env, name, None)
    if base.is_closed:
        return None
    if not isinstance(base, SerialEnv):
        return _UNASKED
    try:
        values = list(getattr(base, name))  # one per worker
    except AttributeError:
        return None
    return values[0] if values and all(v == values[0] for v in values) else _MIXED


def _drives(env: Any, target: Any) -> bool:
    """Whether ``env.set_phase`` reaches ``target``: it is ``target`` (either may be wrapped
    in transforms), or an object that switches several envs (its ``envs``) reaches it."""
    if _base(env) is _base(target):
        return True
    if isinstance(_base(env), EnvBase):  # a batched env answers any getattr from its workers
        return False
    return any(_drives(e, target) for e in getattr(env, "envs", ()) or ())


def _check_collector(collector: Any, env: Any) -> None:
    """Refuse a collector whose env the hook's ``set_phase`` would not reach: its batches
    would be played in the old phase while the hook reports the change as fired."""
    if collector is None:
        return
    if isinstance(collector, MultiCollector):  # AsyncCollector too: one worker process
        raise ValueError(
            f"collector: a {type(collector).__name__} plays its envs in worker processes, "
            "where env.set_phase cannot reach them; use torchrl.collectors.Collector, built "
            "from the env given to the hook"
        )
    played = getattr(collector, "env", None)
    if played is not None and not _drives(env, played):
        raise ValueError(
            f"env: the hook would switch a {type(_base(env)).__name__} that the collector "
            f"does not play (it plays a {type(_base(played)).__name__} of its own: a "
            "collector built from an env factory makes one); give the hook collector.env, or "
            "build the collector from the hook's env"
        )


def _set_phase(env: Any, phase: int) -> None:
    """``env.set_phase(phase)``; a batched env that is not started yet is started first (its
    workers do not exist before: a resume loads the hook's state before any rollout)."""
    base = _batched(env)
    if base is not None and base.is_closed:
        base.start()
    env.set_phase(phase)


class EnvChangeHook(TrainerHookBase):
    """Switch a dynamic environment's phase on the episode count, exactly once per change.

    The change fires at the first check at or after its scheduled episode (with a collector
    yielding whole episodes of ``num_envs`` worlds, exactly at it when ``num_envs`` divides
    the schedule). Firing calls ``env.set_phase(k)``; when a ``collector`` is given it is also
    reset, so that the very next batch is played in the new phase (TorchRL's collectors
    reset finished worlds before yielding, i.e. before the hook could have switched).

    Args:
        schedule: the change schedule.
        env: anything with ``set_phase(int)`` (``make_tag_env``'s envs; a ``TransformedEnv``
            forwards it, and a ``SerialEnv`` or ``ParallelEnv`` of them sets it in every
            worker). Where it says its ``phases``, the schedule must not walk past them (a
            ``ParallelEnv``'s workers are not asked: a loaded state always sets their phase).

    Keyword Args:
        on_change: callables ``f(phase, episodes)`` run after the switch, in order.
        collector: a TorchRL collector to reset after the switch. Its env must be ``env``
            (or what ``env`` switches): a collector that makes its own env (from a factory)
            or plays it in worker processes (``MultiSyncCollector``, ``AsyncCollector``) is
            refused, as its batches would never change phase.
        logger: a TorchRL logger; each change is logged as ``env/phase`` at the episode.
        done_key: where :meth:`count` finds finished episodes in a batch.

    Use it in a hand-written loop (``hook.count(batch)`` then ``hook.step()``, or
    ``hook.step(episodes)``) or register it on TorchRL's ``Trainer``: :meth:`register`
    counts in ``"batch_process"`` and checks in ``"post_steps"``, after the batch's updates.

    Examples:
        >>> from ace_torchrl.envs import ChangeSchedule
        >>> seen = []
        >>> hook = EnvChangeHook(ChangeSchedule(100, (40, 80)), _PhaseLog(seen),
        ...                      on_change=[lambda p, e: seen.append(("cb", p, e))])
        >>> for episodes in (20, 40, 60, 100):
        ...     _ = hook.step(episodes)
        >>> seen
        [('set_phase', 1), ('cb', 1, 40), ('set_phase', 2), ('cb', 2, 100)]
        >>> hook.fired
        [(1, 40), (2, 100)]
    """

    def __init__(
        self,
        schedule: ChangeSchedule,
        env: Any,
        *,
        on_change: Sequence[ChangeCallback] | ChangeCallback = (),
        collector: Any = None,
        logger: Any = None,
        done_key: Any = ("next", "done"),
    ) -> None:
        if not isinstance(schedule, ChangeSchedule):
            raise TypeError(f"schedule must be a ChangeSchedule, got {type(schedule).__name__}")
        batched = _batched(env)
        if (batched is None or not batched.is_closed) and not hasattr(env, "set_phase"):
            raise TypeError(f"env must have set_phase(int); {type(env).__name__} has not")
        phases = _read(env, "phases")
        if phases is _MIXED:
            raise ValueError("env's workers play different phases lists: give them one")
        if phases is not None and phases is not _UNASKED and len(phases) < schedule.num_phases:
            raise ValueError(
                f"the schedule walks through {schedule.num_phases} phases but env has {len(phases)}"
            )
        callbacks = [on_change] if callable(on_change) else list(on_change)
        for cb in callbacks:
            if not callable(cb):
                raise TypeError(f"on_change must be callables f(phase, episodes), got {cb!r}")
        key = done_key if isinstance(done_key, tuple) else (done_key,)
        if not key or not all(isinstance(k, str) for k in key):
            raise TypeError(f"done_key must be a str or a tuple of str, got {done_key!r}")
        _check_collector(collector, env)
        self.schedule = schedule
        self.env = env
        self.callbacks: list[ChangeCallback] = callbacks
        self.collector = collector
        self.logger = logger
        self.done_key = done_key
        self.episodes = 0
        self.fired: list[tuple[int, int]] = []  # (phase, episode at which it fired)

    @property
    def phase(self) -> int:
        """The phase the schedule has reached (changes fired so far)."""
        return len(self.fired)

    @property
    def next_change(self) -> int | None:
        """The episode of the next change, ``None`` after the last."""
        changes = self.schedule.change_episodes
        return changes[self.phase] if self.phase < len(changes) else None

    def count(self, batch: TensorDictBase) -> TensorDictBase:
        """Add the episodes that finished in ``batch`` to the count; returns ``batch``.

        An episode is one env's: a per-agent ``done_key`` (in a group whose batch size adds
        the agents, as TorchRL's multi-agent envs write it) counts an env once, when any of
        its agents is done, as TorchRL's own ``("next", "done")`` does."""
        key = self.done_key if isinstance(self.done_key, tuple) else (self.done_key,)
        done = batch.get(key)
        if len(key) > 1:
            dims = batch.batch_dims
            agents = batch.get(key[:-1]).batch_dims - dims  # the group's agent dimensions
            if agents > 0:
                done = done.flatten(dims, dims + agents).any(dims)
        self.episodes += int(done.sum())
        return batch

    def step(self, episodes: int | None = None) -> list[int]:
        """Fire every change due at ``episodes`` (default: the count); returns the new phases."""
        if episodes is not None:
            if not isinstance(episodes, Integral) or isinstance(episodes, bool) or episodes < 0:
                raise ValueError(f"episodes must be an int >= 0, got {episodes!r}")
            self.episodes = int(episodes)
        new: list[int] = []
        while (nxt := self.next_change) is not None and self.episodes >= nxt:
            phase = self.phase + 1
            self.fired.append((phase, self.episodes))
            _set_phase(self.env, phase)
            new.append(phase)
        if new:
            if self.collector is not None:
                self.collector.reset()
            for phase in new:
                for cb in self.callbacks:
                    cb(phase, self.episodes)
                if self.logger is not None:
                    self.logger.log_scalar("env/phase", phase, step=self.episodes)
        return new

    # --------------------------------------------------------------------- trainer API
    def register(self, trainer, name: str = "env_change") -> None:
        """Count in ``"batch_process"``, fire in ``"post_steps"``; checkpointed with the trainer.

        A trainer that hands ``"batch_process"`` no batch (``async_collection=True``, or a
        collector that writes straight into the replay buffer) is refused: the hook would
        count no episode, and no change would ever fire."""
        collector = getattr(trainer, "collector", None)
        if getattr(trainer, "async_collection", False) or (
            getattr(collector, "replay_buffer", None) is not None
        ):
            raise ValueError(
                "EnvChangeHook counts episodes in the trainer's batches, and this trainer "
                "passes none to 'batch_process' (async_collection=True, or a collector with a "
                "replay_buffer): count them yourself (hook.step(episodes)) instead of "
                "registering the hook"
            )
        if self.collector is None:
            _check_collector(collector, self.env)
            self.collector = collector
        trainer.register_op("batch_process", self.count)
        trainer.register_op("post_steps", self.step)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "fired": list(self.fired),
            "schedule": self.schedule.to_dict(),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        schedule = ChangeSchedule.from_dict(state_dict["schedule"])
        if schedule != self.schedule:
            raise ValueError(
                f"the saved hook ran schedule {schedule.to_dict()}, this one is "
                f"{self.schedule.to_dict()}"
            )
        self.episodes = int(state_dict["episodes"])
        self.fired = [(int(p), int(e)) for p, e in state_dict["fired"]]
        # the env must play the phase the run had reached: phase 0 too, for a state from
        # before the first change loaded into a hook whose env has changed since (a rollback)
        target = self.fired[-1][0] if self.fired else 0
        current = _read(self.env, "phase")
        # an env that does not say its phase is set only when a change had fired; workers in
        # different phases, and a ParallelEnv's (unasked), are always set
        if isinstance(current, int):
            stale = current != target
        else:
            stale = current is _MIXED or current is _UNASKED or bool(self.fired)
        if stale:
            _set_phase(self.env, target)
            if self.collector is not None:  # its worlds were reset in the old phase
                self.collector.reset()


class _PhaseLog:
    """A stand-in env for the docstring example: records ``set_phase`` calls."""

    def __init__(self, log: list) -> None:
        self.log = log

    def set_phase(self, index: int) -> None:
        self.log.append(("set_phase", index))
