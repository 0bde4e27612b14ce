"""A local sweep's runs, each in a spawned process of its own, with its result sent back over
a pipe (:func:`run_local`): a process that dies fails its own run only, and SIGINT or SIGTERM
to the sweep stops every running run after its checkpoint (:class:`SweepInterrupted`)."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ace_torchrl._launch import Terminated, signal_name, signum_of

if TYPE_CHECKING:
    from ace_torchrl.experiments.sweep import Job

__all__ = ["SweepInterrupted", "run_local"]

#: how long a run's process may take to exit once its result is in
EXIT_GRACE_S = 60.0


class SweepInterrupted(Terminated):
    """A local sweep stopped by SIGINT or SIGTERM (``signum``); every job has its result."""


def _raise_interrupted(signum: int, frame: Any) -> None:
    raise SweepInterrupted(signum)


def _worker(conn: Connection, execute: Callable, action: str, config: dict, threads: int) -> None:
    """A job's process: ``execute``'s result, or an interrupt that came before the run set
    its own signal handlers, sent back over ``conn``."""
    signal.signal(signal.SIGTERM, _raise_interrupted)  # until the run sets its own
    try:
        result = execute(action, config, threads)
    except KeyboardInterrupt as err:  # before the run's handlers, or a second signal after
        result = {"ok": False, "error": _interrupted_outside(config, err)}
    conn.send(result)
    conn.close()


def _interrupted_outside(config: dict, err: BaseException) -> str:
    """What a job's interrupt outside its run's own handlers left: a second signal while the
    run stopped (it checkpointed first: a rerun resumes it), or none of it yet."""
    from ace_torchrl.experiments.checkpoint import latest_checkpoint

    run_dir = Path(config["run_dir"]) if config.get("run_dir") else None
    if run_dir is not None and run_dir.is_dir() and latest_checkpoint(run_dir) is not None:
        return (
            f"interrupted ({err!r}) outside its training loop; rerun the sweep to resume it "
            "from its last checkpoint"
        )
    return f"interrupted before it started ({err!r})"


def _died(exitcode: int | None, interrupted: int | None) -> dict[str, Any]:
    """The result of a job whose process ended without sending one (``exitcode``: the
    process's, negative for the signal that killed it)."""
    how = (
        f"killed by {signal_name(-exitcode)}"
        if exitcode is not None and exitcode < 0
        else f"exit code {exitcode}"
    )
    if interrupted is not None:  # hit while it was starting, before it could stop cleanly
        return {"ok": False, "error": f"interrupted before it started (its process: {how})"}
    return {
        "ok": False,
        "error": f"its worker process died ({how}; e.g. killed for memory): rerun the sweep "
        "to resume it from its last checkpoint",
    }


class _Slot:
    """One running job: its process and both ends of its result pipe."""

    def __init__(self, job: Job, process: Any, recv: Connection, send: Connection) -> None:
        self.job, self.process, self.recv, self.send = job, process, recv, send

    def finish(self, interrupted: int | None = None) -> None:
        """Fill the job's result from the pipe (or say how its process ended) and reap the
        process. Safe to call again after an interrupt cut it short."""
        self.send.close()  # the parent's copy (closed once the child has started): EOF
        try:  # on the pipe then means the child is gone
            if not self.job.result and self.process.pid is not None:
                with contextlib.suppress(EOFError, OSError):  # it died before it sent one
                    self.job.result = self.recv.recv()
        finally:
            self.recv.close()
            if self.process.pid is not None:
                self.process.join(timeout=EXIT_GRACE_S)
                if self.process.is_alive():  # its result is in, but its exit hangs
                    self.process.kill()
                    self.process.join()
        if not self.job.result:
            if self.process.pid is None:
                self.job.result = {"ok": False, "error": "not started: the sweep was interrupted"}
            else:
                self.job.result = _died(self.process.exitcode, interrupted)

    def signal(self, signum: int) -> None:
        if self.process.pid is not None:
            with contextlib.suppress(OSError, ValueError):  # already gone
                os.kill(self.process.pid, signum)


def _stop_all(running: dict[Connection, _Slot], signum: int) -> None:
    """Send every running job ``signum`` and collect each result (each run stops after its
    checkpoint). A second SIGINT or SIGTERM meanwhile is passed on, and the collecting goes
    on: no run is left going, or unreaped, behind the sweep."""
    for slot in running.values():
        slot.signal(signum)
    while running:
        conn = next(iter(running))
        try:
            running[conn].finish(interrupted=signum)
        except KeyboardInterrupt as again:
            for slot in running.values():
                slot.signal(signum_of(again))
            continue
        del running[conn]


def run_local(todo: list[Job], workers: int, threads: int, execute: Callable) -> None:
    """Run ``todo`` with ``execute(action, config, threads)``, at most ``workers`` at once,
    each in a process of its own (spawned for it: a run's memory is returned when it ends,
    and each run's peak RSS, summary.json's ``peak_rss_mb``, is its own).

    A process that dies (killed for memory, say) fails its own job only; the others go on.
    On SIGINT (Ctrl-C) or SIGTERM to the sweep, no queued run starts (each is marked not
    started) and the running ones are sent the same signal: each stops after a checkpoint,
    and its result says so. Then :class:`SweepInterrupted` (a ``KeyboardInterrupt``) is
    raised, with the signal. An error of the sweep's own stops the running ones with
    SIGTERM the same way before it is raised.
    """
    ctx = get_context("spawn")
    queue = list(todo)
    running: dict[Connection, _Slot] = {}  # result pipe -> its job
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_interrupted)
    try:
        try:
            while queue or running:
                while queue and len(running) < workers:
                    job = queue[0]
                    recv, send = ctx.Pipe(duplex=False)
                    args = (send, execute, job.action, job.config.to_dict(), threads)
                    slot = _Slot(job, ctx.Process(target=_worker, args=args), recv, send)
                    running[recv] = slot  # tracked before it starts: an interrupt finds it
                    queue.pop(0)
                    slot.process.start()
                    send.close()  # the child's end: EOF here once the child is gone
                for conn in wait(list(running)):
                    running[conn].finish()
                    del running[conn]  # only once finished: an interrupt finds it too
        except KeyboardInterrupt as err:
            signum = signum_of(err)
            for job in queue:
                job.result = {"ok": False, "error": "not started: the sweep was interrupted"}
            _stop_all(running, signum)
            raise SweepInterrupted(signum) from None
    finally:
        _stop_all(running, signal.SIGTERM)  # the sweep's own error: no orphaned runs
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
