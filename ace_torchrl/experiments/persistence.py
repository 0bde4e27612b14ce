"""Checkpoints, resume and signals for :class:`~ace_torchrl.experiments.runner.Run`.

Every checkpoint is taken at a batch boundary. A regular one (every ``checkpoint_every``
episodes) is, in a run that goes on, followed by a full collector reset; a resume restores
everything and performs that same reset. A SIGINT/SIGTERM checkpoint between two regular ones
is not: there the run had already drawn its next episodes (the collector's auto-reset), so it
stores the env's random state from just before that reset, which the resume's reset replays.
Interrupted (SIGKILL, SIGTERM) and uninterrupted runs therefore play the same episodes and
write the same ``metrics.csv`` and ``summary.json`` (``tests/test_resume.py``).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import threading
from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ace_torchrl.experiments.checkpoint import (
    CheckpointError,
    check_writable_dir,
    clean_temporary,
    io_reason,
    latest_checkpoint,
    lock_run_dir,
    unlock_run_dir,
    write_atomic,
    write_checkpoint,
)
from ace_torchrl.experiments.config import (
    BOOKKEEPING_FIELDS,
    RESUME_BOOKKEEPING,
    ConfigError,
    TrainConfig,
    schema,
    schema_difference,
    validate,
)
from ace_torchrl.experiments.methods import (
    RESOLVED_RECORDS,
    check_settings_held,
    method_settings,
)
from ace_torchrl.experiments.recording import LOGGED_THROUGH_FILE
from ace_torchrl.experiments.records import DIVERGED_FILE
from ace_torchrl.experiments.run_records import match_threads_of, warn_of_another_platform

__all__ = ["Interrupted", "Persistence", "TrainingError", "restore_signal_handlers"]


def _lock(run_dir: Path) -> int | None:
    """``run_dir``'s lock (:func:`~ace_torchrl.experiments.checkpoint.lock_run_dir`), or a
    ``ConfigError`` naming the process that runs it, or saying that ``run_dir`` cannot hold a
    lock file (read-only, not ours)."""
    try:
        return lock_run_dir(run_dir)
    except BlockingIOError as err:
        raise ConfigError(err.strerror) from None
    except OSError as err:  # RUN_DIR/.lock cannot be made: nothing in run_dir could be written
        raise ConfigError(
            f"run_dir={str(run_dir)!r} is not writable: {err.strerror or err}"
        ) from None


class TrainingError(RuntimeError):
    """The run stopped on a fault (e.g. a NaN); the message says what, when, and how to resume."""


class Interrupted(RuntimeError):
    """SIGINT or SIGTERM stopped the run after writing a checkpoint."""

    def __init__(self, signum: int, run_dir: Path, checkpoint: Path, episodes: int) -> None:
        self.signum = signum
        name = signal.Signals(signum).name
        super().__init__(
            f"{name} at episode {episodes}: checkpoint written to {checkpoint}; "
            f"resume with: ace-torchrl resume {run_dir}"
        )


#: What a run writes into its directory; a new run refuses a directory holding any of them.
RUN_RECORDS = ("metrics.csv", "summary.json", "checkpoints", LOGGED_THROUGH_FILE)


class Persistence:
    """What :class:`~ace_torchrl.experiments.runner.Run` needs to survive: state, checkpoints,
    resume, signal handling. Mixed into ``Run``; it reads the run's attributes."""

    # ----------------------------------------------------------- run directory
    def _fresh_run_dir(self) -> Path:
        """The directory a new run writes to; ``ConfigError`` if it already holds a run. Only
        reads, so a run checks it before it builds anything (the env included)."""
        cfg = self.config
        run_dir = (
            Path(cfg.run_dir)
            if cfg.run_dir
            else Path("runs") / cfg.preset / cfg.method / f"seed{cfg.seed}"
        )
        # any of a run's records: an earlier run may have left some (a stale checkpoint
        # would outrank the new ones, a stale summary.json mark the new run finished)
        held = [name for name in RUN_RECORDS if (run_dir / name).exists()]
        if held:
            raise ConfigError(
                f"run_dir={str(run_dir)!r} already holds a run ({', '.join(held)}): resume it "
                f"with `ace-torchrl resume {run_dir}`, or choose another run_dir (or delete "
                "this one)"
            )
        check_writable_dir(run_dir, "run_dir")  # a file in its way, say
        return run_dir

    def _prepare_run_dir(self) -> Path:
        run_dir = self._fresh_run_dir()  # checked again: another process may have started
        cfg = self.config
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
            probe = run_dir / f".write-test-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as err:
            raise ConfigError(
                f"run_dir={str(run_dir)!r} is not writable: {err.strerror or err}"
            ) from None
        self._run_lock = _lock(run_dir)  # held until run() ends (two trains of one directory)
        (run_dir / DIVERGED_FILE).unlink(missing_ok=True)  # an older run's, left in the directory
        self.config = cfg = cfg.replace(run_dir=str(run_dir), episodes=self.schedule.num_episodes)
        resolved = cfg.to_dict()
        resolved["resolved_schedule"] = self.schedule.to_dict()
        resolved["resolved_settings"] = method_settings(cfg)  # what it reads, for its record
        resolved["schema"] = schema()
        write_atomic(run_dir / "config.json", json.dumps(resolved, indent=2, sort_keys=True))
        return run_dir

    def _release(self, exit_code: int) -> None:
        """Let go what the run holds, of whatever was built: the collector's env, metrics.csv,
        the logger's run (finished with ``exit_code``: 0 done, else failed, interrupted or
        refused) and the run directory's lock. A failed run in a process that goes on (a
        script's loop over seeds) must not leave its wandb run open: the next run's
        ``wandb.init`` would return it and log there. Each part is let go, whatever the others
        do; with ``exit_code`` 0 the first failure to let go is raised after them (the run
        fails, its logger's run too), otherwise (another error is on its way) none is."""
        parts = self.__dict__
        failure: Exception | None = None
        for name, close in (("collector", "shutdown"), ("metrics", "close")):
            thing = parts.get(name)
            if thing is not None:
                try:
                    getattr(thing, close)()
                except Exception as err:
                    failure = failure or err
        try:
            if parts.get("logger") is not None:
                self.logger.finish(1 if failure is not None else exit_code)
        finally:
            unlock_run_dir(parts.pop("_run_lock", None))
        if failure is not None and not exit_code:
            raise failure

    def _record_divergence(self, err: Exception) -> None:
        """``diverged.json``: what turned non-finite, at which episode and update. A report
        lists the run as diverged, not as one still going; best effort (the run is failing
        already: a full disk must not hide its error)."""
        record = {"what": str(err), "episode": self.episodes, "updates": self.updates}
        with contextlib.suppress(OSError):
            write_atomic(self.run_dir / DIVERGED_FILE, json.dumps(record, indent=2))

    # ------------------------------------------------------------- checkpoints
    def _next_checkpoint(self) -> int | None:
        every = self.config.checkpoint_every
        return None if not every else (self.episodes // every + 1) * every

    def _last_good(self) -> str:
        path = latest_checkpoint(self.run_dir)
        return f"the last good checkpoint is {path}" if path else "no checkpoint was written yet"

    def state_dict(self, *, replay_reset: bool = False) -> dict[str, Any]:
        """Everything a resume needs besides the replay buffer (written with its own dumps).

        ``replay_reset``: store the env's random state from before its last full reset (see
        the module docstring), for a checkpoint that no collector reset follows.
        """
        env_rng = self.env.rng_state_before_reset() if replay_reset else self.env.get_rng_state()
        return {
            "config": self.config.to_dict(),
            "agent": self.agent.state_dict(),
            "noise": [m.state_dict() for m in self.noise],
            "hook": self.hook.state_dict(),
            "aw_detectors": {t: d.state_dict() for t, d in self._aw_detectors.items()},
            "change_detectors": {t: d.state_dict() for t, d in self._change_detectors.items()},
            "detections": list(self.detections),
            "counters": {
                "episodes": self.episodes,
                "env_steps": self.env_steps,
                "updates": self.updates,
                "credit": self._credit,
                "noise_frames": self._noise_frames,
                "next_eval": self._next_eval,
                "metrics_rows": self.metrics.rows if self.metrics is not None else 0,
                "elapsed": self._elapsed,
            },
            "returns": {
                p: {t: list(v) for t, v in teams.items()} for p, teams in self._returns.items()
            },
            "phase_wall": dict(self._phase_wall),
            "platforms": [dict(p) for p in self._platforms],
            "rng": {
                "torch": torch.get_rng_state(),
                "numpy": np.random.get_state(),
                "python": random.getstate(),
                "cuda": _cuda_rng_state(),
                "env": env_rng,
                "eval_env": None if self._eval_env is None else self._eval_env.get_rng_state(),
            },
        }

    def checkpoint(
        self, *, replay_reset: bool = False, state: dict[str, Any] | None = None
    ) -> Path:
        """Write an atomic checkpoint of the whole run (see :mod:`.checkpoint`).

        Every checkpoint is taken at a batch boundary. A resume restores it, then resets the
        collector: where a regular checkpoint's run resets too, and where ``replay_reset``
        (a checkpoint no reset follows) replays the auto-reset the run had already made.
        Interrupted and uninterrupted runs therefore play the same episodes.

        ``state``: a :meth:`state_dict` taken earlier at this batch boundary (the end
        checkpoint's, from before the final cross-play); ``None`` takes it now.
        """
        if state is None:
            state = self.state_dict(replay_reset=replay_reset)
        if self.metrics is not None:  # the rows it counts, on the disk before it is
            try:
                self.metrics.sync()
            except OSError as err:
                raise TrainingError(
                    f"could not write metrics.csv ({io_reason(err)}); {self._last_good()}"
                ) from err

        def fill(tmp: Path) -> None:
            torch.save(state, tmp / "state.pt")
            self.buffer.dumps(tmp / "buffer")

        try:
            return write_checkpoint(self.run_dir, self.episodes, fill)
        except (OSError, CheckpointError) as err:
            raise TrainingError(str(err)) from err

    @classmethod
    def resume(
        cls,
        run_dir: str | Path,
        *,
        bookkeeping: Mapping[str, Any] | None = None,
        match_threads: bool = False,
    ) -> Persistence:
        """A run rebuilt from ``run_dir``'s newest complete checkpoint, ready to :meth:`run`.

        ``bookkeeping``: new values for fields that do not change what the run computes
        (``RESUME_BOOKKEEPING``: ``logger``, wandb's names, ``progress``,
        ``keep_checkpoints``), as a sweep's rerun gives them; ``config.json`` is rewritten
        with them. Any other field is refused.

        Refuses (``ConfigError``) when there is no complete checkpoint, when this code's
        config schema differs from the one the run was started with, or when
        ``config.json`` no longer matches the config the checkpoint was taken with.

        ``match_threads``: set torch's thread count (``torch.set_num_threads``, for the whole
        process) to the one the run last ran at, so that the resume computes the floats the
        uninterrupted run would have. The CLI's ``resume`` and a sweep's rerun do, as they
        own their process. Otherwise, and for what no setting mends (another CPU, torch or
        TorchRL), a resume on another platform warns before any work, naming what differs;
        ``summary.json``'s ``platforms`` then records each stretch's, and a report flags the
        seed as not paired by platform.
        """
        extra = dict(bookkeeping or {})
        other = sorted(set(extra) - RESUME_BOOKKEEPING)
        if other:
            raise ConfigError(
                f"bookkeeping: {other} cannot be set on a resume (they change what the run "
                f"computes, or are not fields); it takes {sorted(RESUME_BOOKKEEPING)}"
            )
        run_dir = Path(run_dir)
        config_path = run_dir / "config.json"
        if not config_path.exists():
            raise ConfigError(f"{str(run_dir)!r} is not a run directory (no config.json)")
        try:
            saved = json.loads(config_path.read_text())
        except ValueError as err:
            raise ConfigError(f"{str(config_path)!r} is not a whole config ({err})") from None
        if not isinstance(saved, dict) or not isinstance(saved.get("schema"), dict):
            what = "no schema" if isinstance(saved, dict) else f"a {type(saved).__name__}"
            raise ConfigError(  # not one a run wrote: its fields would each be listed as new
                f"{str(config_path)!r} is not a whole config (it holds {what}, not a run's "
                "object of fields and their schema)"
            )
        diff = schema_difference(saved.pop("schema", {}))
        if diff:
            raise ConfigError(
                f"the run in {str(run_dir)!r} was made by another version of the config schema: "
                + "; ".join(diff)
            )
        records = {k: saved.pop(k, None) for k in RESOLVED_RECORDS if k != "schema"}
        config = TrainConfig.from_dict(saved).replace(run_dir=str(run_dir))
        lock = _lock(run_dir)  # held until run() ends: nothing below races a live run
        try:
            run = cls._resume_locked(run_dir, config, extra, match_threads, records)
        except BaseException:
            unlock_run_dir(lock)
            raise
        run._run_lock = lock
        return run

    @classmethod
    def _resume_locked(
        cls,
        run_dir: Path,
        config: TrainConfig,
        bookkeeping: dict[str, Any],
        match_threads: bool,
        records: dict[str, Any],
    ) -> Persistence:
        clean_temporary(run_dir)
        ckpt = latest_checkpoint(run_dir)
        if ckpt is None:
            if (run_dir / "summary.json").exists():
                raise ConfigError(
                    f"{str(run_dir)!r} is a finished run (summary.json) that kept no "
                    "checkpoint (keep_checkpoints=false): there is nothing to resume"
                )
            raise ConfigError(
                f"{str(run_dir)!r} has no complete checkpoint to resume from (the run stopped "
                "before its first one): delete the directory and train it again"
            )
        # on the CPU first: a CUDA run's checkpoint opens on a host without CUDA too (and is
        # refused there, naming the device); the modules' load_state_dict moves it back
        try:
            state = torch.load(ckpt / "state.pt", weights_only=False, map_location="cpu")
            state["counters"]["metrics_rows"]
        except Exception as err:  # a damaged disk: its COMPLETE marker was written after it
            raise ConfigError(
                f"checkpoint {str(ckpt)!r} is unreadable ({type(err).__name__}: {err}); to "
                "resume from the one before it, delete this checkpoint's directory"
            ) from None
        counted = state["counters"]["metrics_rows"]
        metrics = run_dir / "metrics.csv"
        held = max(0, len(metrics.read_text().splitlines()) - 1) if metrics.exists() else 0
        if held < counted:  # resumed, the run would go on after a gap in its rows
            raise ConfigError(
                f"{str(metrics)!r} holds {held} rows, fewer than the {counted} its checkpoint "
                f"{ckpt.name} counts (rows lost in a crash, or the file edited): the resumed "
                "run's record would have a gap; delete the directory and train it again"
            )
        changed = sorted(  # run_dir: where the run is now; the rest of the bookkeeping: a
            # rerun of a sweep may have set it anew (config.json, then a kill before a checkpoint)
            k
            for k, v in config.to_dict().items()
            if k not in BOOKKEEPING_FIELDS and state["config"].get(k) != v
        )
        if changed:
            detail = ", ".join(
                f"{k}: {state['config'].get(k)!r} -> {getattr(config, k)!r}" for k in changed
            )
            raise ConfigError(f"config.json no longer matches the run's checkpoint ({detail})")
        # a finished run's resume computes nothing: it hands back its summary
        finished = (
            config.episodes is not None
            and state["counters"]["episodes"] >= config.episodes
            and (run_dir / "summary.json").exists()
        )
        if not finished:
            check_settings_held(records, config, run_dir)
        rewrite = any(getattr(config, k) != v for k, v in bookkeeping.items())
        if rewrite:
            config = config.replace(**bookkeeping)
            validate(config)
        run = cls(config, _resuming=True)
        threads = torch.get_num_threads()  # set back if the resume is refused
        stretches = [] if finished else list(state.get("platforms") or [])
        try:  # a refused resume lets go what was built (the lock is resume()'s to let go)
            if match_threads and stretches:  # before _restore, which may evaluate
                match_threads_of(stretches[-1])
            run._restore(ckpt, state)
            if rewrite:  # config.json says what the run now does, once it is resumed (a
                # refused resume leaves it as it was)
                saved = json.loads((run_dir / "config.json").read_text())
                saved.update({k: getattr(config, k) for k in bookkeeping})
                try:
                    write_atomic(
                        run_dir / "config.json", json.dumps(saved, indent=2, sort_keys=True)
                    )
                except OSError as err:  # a full disk: the file is kept as it was
                    raise ConfigError(
                        f"could not write {str(run_dir / 'config.json')!r} with the new "
                        f"bookkeeping ({io_reason(err)}); nothing was resumed"
                    ) from err
        except BaseException:
            torch.set_num_threads(threads)
            run._release(1)
            raise
        (run_dir / DIVERGED_FILE).unlink(missing_ok=True)  # going on: no longer a stopped run
        if stretches:
            warn_of_another_platform(run_dir, stretches[-1], match_threads)
        return run

    def _restore(self, ckpt: Path, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        for module, module_state in zip(self.noise, state["noise"], strict=True):
            module.load_state_dict(module_state)
        self.hook.load_state_dict(state["hook"])  # puts the env in the phase it had reached
        for team, detector in self._aw_detectors.items():
            detector.load_state_dict(state["aw_detectors"][team])
        for team, detector in self._change_detectors.items():
            detector.load_state_dict(state["change_detectors"][team])
        self.detections = list(state["detections"])
        try:
            self.buffer.loads(ckpt / "buffer")
        except Exception as err:  # files lost or damaged after the COMPLETE marker went down
            raise ConfigError(
                f"checkpoint {str(ckpt)!r} has an unreadable replay buffer ({type(err).__name__}: "
                f"{err}); to resume from the one before it, delete this checkpoint's directory"
            ) from None
        c = state["counters"]
        self.episodes, self.env_steps, self.updates = c["episodes"], c["env_steps"], c["updates"]
        self._credit, self._noise_frames, self._next_eval = (
            c["credit"],
            c["noise_frames"],
            c["next_eval"],
        )
        self._elapsed = c["elapsed"]
        self._returns = defaultdict(lambda: defaultdict(list))
        for p, teams in state["returns"].items():
            for team, values in teams.items():
                self._returns[int(p)][team] = list(values)
        self._phase_wall = defaultdict(float, {int(k): v for k, v in state["phase_wall"].items()})
        # absent from checkpoints made before it was kept: run() notes the platform from here
        self._platforms = [dict(p) for p in state.get("platforms", ())]
        self._metrics_keep_rows = c["metrics_rows"]  # run() drops the rows after this checkpoint
        rng = state["rng"]
        if rng["eval_env"] is not None:
            self.evaluate(())  # builds the evaluation env; its state is restored next
            self._eval_env.set_rng_state(rng["eval_env"])
        torch.set_rng_state(rng["torch"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        _restore_cuda_rng(rng.get("cuda"))  # absent from checkpoints made before it was kept
        self.env.set_rng_state(rng["env"])
        self.collector.reset()  # where the interrupted run went on after this checkpoint

    # ----------------------------------------------------------------- signals
    def _install_signal_handlers(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}

        def stop(signum, frame):  # finish the iteration, checkpoint, then stop
            self._stop = signum

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, stop)
        return previous


def _cuda_rng_state() -> list[torch.Tensor] | None:
    """Every CUDA generator's state where this process has used CUDA, else ``None``: a CUDA
    run draws its exploration noise there (TorchRL's noise modules sit on the device)."""
    return torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None


def _restore_cuda_rng(states: list[torch.Tensor] | None) -> None:
    """Set the CUDA generators back to ``states`` (``None``: a CPU run's checkpoint)."""
    if states and torch.cuda.is_available():
        for device, state in enumerate(states[: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(state, device)


def restore_signal_handlers(previous: dict[int, Any]) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)
