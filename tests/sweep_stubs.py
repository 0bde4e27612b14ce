"""Stand-ins for ``sweep._execute`` that a spawned worker unpickles by name.

They live apart from ``test_sweep.py``, whose ``from conftest import ...`` a worker would
resolve to the repository's own ``conftest.py`` (``make test`` collects from the root).
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path


def die(action, config, threads):
    """A worker that dies as one killed for memory does."""
    os._exit(137)


def seed0_ok_others_wait_for_sigint(action, config, threads):
    """Seed 0 ends at once; any other run waits for SIGINT, as a run stops on it."""
    if config["seed"] == 0:
        return {"ok": True, "summary": {}}
    stopped = []
    signal.signal(signal.SIGINT, lambda *_: stopped.append(True))
    Path(config["run_dir"]).mkdir(parents=True, exist_ok=True)
    (Path(config["run_dir"]) / "waiting").write_text("")
    deadline = time.monotonic() + 60
    while not stopped and time.monotonic() < deadline:
        time.sleep(0.02)
    return {"ok": False, "error": "Interrupted: stopped by SIGINT" if stopped else "no SIGINT"}
