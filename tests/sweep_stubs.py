"""Stand-ins for ``sweep._execute`` that a spawned worker unpickles by name.

They live apart from ``test_sweep.py``, whose ``from conftest import ...`` a worker would
resolve to the repository's own ``conftest.py`` (``make test`` collects from the root).
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def wait_until(done, timeout: float = 60.0) -> None:
    """Poll ``done()`` until it is true or ``timeout`` seconds have passed."""
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        time.sleep(0.02)


def _mark(config, name: str) -> None:
    """A file ``name`` in the run's folder: the test's sign that the run got there."""
    Path(config["run_dir"]).mkdir(parents=True, exist_ok=True)
    (Path(config["run_dir"]) / name).write_text("")


def _wait_for_a_signal(config) -> str | None:
    """Mark the run ``waiting``, then wait for SIGINT or SIGTERM, as a run stops on either;
    the signal's name (``None``: none came)."""
    stopped = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _: stopped.append(signal.Signals(signum).name))
    _mark(config, "waiting")
    wait_until(lambda: stopped)
    return stopped[0] if stopped else None


def die(action, config, threads):
    """A worker that dies as one killed for memory does."""
    os._exit(137)


def seed0_dies_others_ok(action, config, threads):
    """Seed 0's worker dies once seed 1 has started; the other runs end normally."""
    if config["seed"] == 0:
        wait_until((Path(config["run_dir"]).parent / "seed1" / "started").exists)
        os._exit(137)
    _mark(config, "started")
    time.sleep(0.5)  # still running when seed 0 dies
    return {"ok": True, "summary": {}}


def seed0_ok_others_wait_for_sigint(action, config, threads):
    """Seed 0 ends at once; any other run waits for SIGINT or SIGTERM, as a run stops on
    either."""
    if config["seed"] == 0:
        return {"ok": True, "summary": {}}
    stopped = _wait_for_a_signal(config)
    return {"ok": False, "error": f"Interrupted: stopped by {stopped}" if stopped else "none"}


def interrupted_before_the_run(action, config, threads):
    """A worker hit by Ctrl-C before its run set its own handlers."""
    raise KeyboardInterrupt


def stop_slowly_on_a_signal(action, config, threads):
    """A run that takes a second to stop on SIGINT or SIGTERM, as one writing its checkpoint."""
    stopped = _wait_for_a_signal(config)
    time.sleep(1.0)
    return {"ok": False, "error": "Interrupted: stopped" if stopped else "none"}


def killed_by_a_real_time_signal(action, config, threads):
    signal.signal(signal.SIGRTMIN + 5, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGRTMIN + 5)
    time.sleep(10)
