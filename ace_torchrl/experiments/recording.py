"""Where a run's numbers go: ``metrics.csv`` always, a TorchRL logger when asked.

* :class:`MetricsCSV`: one row per logged step, a fixed header, flushed on every row.
* :func:`make_logger`: TorchRL's ``WandbLogger`` (offline by itself when there is no
  account or no network, never blocking on it) or ``TensorboardLogger``, wrapped so that a
  logger failure is reported once and never stops the run (:class:`SafeLogger`).
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import socket
import urllib.parse
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ace_torchrl.experiments.checkpoint import write_atomic
from ace_torchrl.experiments.config import ConfigError

__all__ = [
    "LOGGERS",
    "MetricsCSV",
    "SafeLogger",
    "log_destination",
    "logged_through",
    "make_logger",
    "open_metrics",
    "wandb_online",
    "wandb_run_id",
]

_log = logging.getLogger("ace_torchrl")

#: Values of ``TrainConfig.logger``.
LOGGERS: tuple[str, ...] = ("csv", "wandb", "tensorboard")


class MetricsCSV:
    """Append rows with a fixed set of columns to a CSV file (header written once).

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "metrics.csv"
        >>> out = MetricsCSV(path, ["episodes", "loss"])
        >>> out.write({"episodes": 10, "loss": 0.5}); out.write({"episodes": 20})
        >>> path.read_text().splitlines()
        ['episodes,loss', '10,0.5', '20,']
    """

    def __init__(
        self,
        path: str | Path,
        columns: Sequence[str],
        *,
        keep_rows: int | None = None,
        on_drop: Callable[[list[dict[str, str]]], None] | None = None,
    ) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        #: The rows a resume dropped (written after its checkpoint, played again now).
        self.dropped: list[dict[str, str]] = []
        if keep_rows is not None and self.path.exists():
            self._truncate(keep_rows, on_drop)
        self.rows = max(0, len(self.path.read_text().splitlines()) - 1) if self.path.exists() else 0
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._file = self.path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.columns, extrasaction="ignore")
        if new:
            try:
                self._writer.writeheader()
                self._file.flush()
            except OSError:  # no empty metrics.csv left: it would read as a run begun
                self._file.close()
                self.path.unlink(missing_ok=True)
                raise

    def write(self, row: Mapping[str, Any]) -> None:
        clean = {}
        for k, v in row.items():
            if isinstance(v, float):
                v = "" if math.isnan(v) else float(f"{v:.6g}")
            clean[k] = v
        self._writer.writerow(clean)
        self._file.flush()
        self.rows += 1

    def sync(self) -> None:
        """Put the rows written so far on the disk (``fsync``): a checkpoint counts them
        (``metrics_rows``), so they must outlive a power loss that the checkpoint outlives."""
        self._file.flush()
        os.fsync(self._file.fileno())

    def _truncate(self, rows: int, on_drop: Callable[[list[dict[str, str]]], None] | None) -> None:
        """Keep the header and the first ``rows`` rows (a resume drops what came after its
        checkpoint), written atomically; ``on_drop`` sees the dropped rows before they go."""
        lines = self.path.read_text().splitlines(keepends=True)
        if len(lines) > rows + 1:
            self.dropped = list(csv.DictReader(lines[:1] + lines[rows + 1 :]))
        if on_drop is not None:
            on_drop(self.dropped)
        write_atomic(self.path, "".join(lines[: rows + 1]))

    def close(self) -> None:
        self._file.close()


class SafeLogger:
    """A TorchRL logger whose failures are logged once and otherwise ignored, and which a
    resume keeps from getting the steps it already has (:meth:`skip_through`)."""

    def __init__(self, logger: Any) -> None:
        self.logger = logger
        self._failed = False
        self._finished = False
        self._skip_through: int | None = None

    def skip_through(self, step: int) -> None:
        """Send nothing logged at ``step`` or before: a resume plays again the steps after its
        checkpoint, which the logger already has (a resume is identical row for row)."""
        self._skip_through = step

    def _skipped(self, step: int | None) -> bool:
        return step is not None and self._skip_through is not None and step <= self._skip_through

    def _guard(self, name: str, *args: Any, **kwargs: Any) -> None:
        if self._failed:
            return
        try:
            getattr(self.logger, name)(*args, **kwargs)
        except Exception as err:  # a logger must never kill a training run
            self._failed = True
            _log.warning(
                "logger %s failed (%s); continuing with metrics.csv only",
                type(self.logger).__name__,
                err,
            )

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if not self._skipped(step):
            self._guard("log_scalar", name, value, step=step)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        if not self._skipped(step):
            self._guard("log_metrics", dict(metrics), step=step)

    def log_hparams(self, cfg: Mapping[str, Any]) -> None:
        """The config as it is (wandb keeps its lists and dicts), or, where the logger takes
        scalars and strings only (TensorBoard's ``add_hparams``), with them as JSON text. A
        failure here leaves the metrics logging."""
        if self._failed:
            return
        cfg = dict(cfg)
        try:  # (the metrics matter more than the config's copy: a failure is a warning)
            try:
                self.logger.log_hparams(cfg)
            except (TypeError, ValueError):  # scalars and strings only
                self.logger.log_hparams(
                    {
                        k: v
                        if v is None or isinstance(v, (bool, int, float, str))
                        else json.dumps(v)
                        for k, v in cfg.items()
                    }
                )
        except Exception as err:
            _log.warning("logger %s could not log the config (%s)", type(self.logger).__name__, err)

    def finish(self, exit_code: int = 0) -> None:
        """End the logger's run, as TorchRL's ``Logger.shutdown`` does, with ``exit_code``
        (wandb marks a run failed by any but 0): wandb's ``finish``, or a writer's ``close``
        (TensorBoard's, which flushes). A run left open is the one the next ``wandb.init``
        of the process returns: a later run there would log into it. Once; best effort."""
        if self._finished:
            return
        self._finished = True
        experiment = getattr(self.logger, "experiment", None)
        try:
            if callable(getattr(experiment, "finish", None)):
                experiment.finish(exit_code=exit_code)
            elif callable(getattr(experiment, "close", None)):
                experiment.close()
        except Exception as err:  # a logger never fails a run, nor hides its error
            _log.warning("logger %s could not finish (%s)", type(self.logger).__name__, err)


#: Where a run keeps the last step its logger's destination has (:func:`logged_through`).
LOGGED_THROUGH_FILE = "logged_through.json"


def log_destination(config: Any) -> dict[str, Any]:
    """Where a run's logger sends its steps: the kind, and for wandb the project (the run id
    is the run directory's own, :func:`wandb_run_id`)."""
    if config.logger != "wandb":
        return {"logger": config.logger}
    # wandb finds a run by project and id (the run directory's): its group, a display field
    # (None is the preset), does not make another destination
    return {"logger": "wandb", "project": config.wandb_project}


def logged_through(
    run_dir: str | Path, destination: Mapping[str, Any], replayed: Sequence[int] = ()
) -> int | None:
    """The last step that ``destination`` (the run's logger: its kind, and wandb's project)
    already has, or ``None``; kept in ``RUN_DIR/logged_through.json`` (written atomically).

    A resume plays again the steps after its checkpoint (``replayed``: those of the rows it
    dropped from ``metrics.csv``). The mark is the highest step ever replayed for this
    destination, so a second crash before the next checkpoint still skips what the first
    attempt sent. A resume that logs somewhere else (another ``logger`` or ``wandb_project``)
    starts the mark afresh: the new destination has none of those steps. Another
    ``wandb_group`` is the same wandb run (wandb finds it by project and id).

    Examples:
        >>> import tempfile
        >>> run_dir = tempfile.mkdtemp()
        >>> wandb = {"logger": "wandb", "project": "p"}
        >>> logged_through(run_dir, wandb) is None  # a fresh run
        True
        >>> logged_through(run_dir, wandb, [30, 40])  # a crash at 40, resumed from 20
        40
        >>> logged_through(run_dir, wandb, [30])  # killed again at 30, resumed from 20
        40
        >>> logged_through(run_dir, {"logger": "tensorboard"}, [30]) is None  # elsewhere now
        True
    """
    path = Path(run_dir) / LOGGED_THROUGH_FILE
    destination = dict(destination)
    through = max(replayed, default=None)
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):  # none yet (a fresh run, or one from an older version)
        saved = None
    if isinstance(saved, dict):
        before = saved.get("destination")
        if isinstance(before, dict) and before.get("logger") == "wandb":
            before = {k: v for k, v in before.items() if k != "group"}  # kept until 2026-12-25
        if before != destination:
            through = None  # another destination: it has none of the earlier steps
        elif isinstance(saved.get("through"), int):
            through = saved["through"] if through is None else max(saved["through"], through)
    write_atomic(path, json.dumps({"destination": destination, "through": through}) + "\n")
    return through


def open_metrics(
    run_dir: str | Path,
    columns: Sequence[str],
    keep_rows: int | None,
    destination: Mapping[str, Any],
) -> tuple[MetricsCSV, int | None]:
    """A run's ``metrics.csv``, and the last step its logger's destination already has.

    ``keep_rows``: a resume's (its checkpoint's row count; ``None`` for a fresh run). The rows
    after them are dropped, and their steps noted first (:func:`logged_through`), so a kill in
    between loses no mark.
    """
    through: list[int | None] = []

    def mark(dropped: list[dict[str, str]]) -> None:
        replayed = []
        for r in dropped:  # a tail cut by a crash (NUL bytes, half a row) is no step
            with contextlib.suppress(TypeError, ValueError):
                replayed.append(int(r["episodes"]))
        through.append(logged_through(run_dir, destination, replayed))

    metrics = MetricsCSV(Path(run_dir) / "metrics.csv", columns, keep_rows=keep_rows, on_drop=mark)
    if not through:  # a fresh run: its destination noted, no step yet
        mark([])
    return metrics, through[0]


def wandb_online(timeout: float = 2.0) -> bool:
    """Whether wandb can log online: credentials exist and its server answers quickly."""
    if os.environ.get("WANDB_MODE", "").lower() in ("offline", "dryrun", "disabled"):
        return False
    try:
        url = urllib.parse.urlsplit(os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai"))
        host = url.hostname or "api.wandb.ai"
        port = url.port or (80 if url.scheme == "http" else 443)  # a self-hosted server's own
    except ValueError as err:  # a malformed port or host: no server to reach
        _log.warning("WANDB_BASE_URL is not a URL wandb can reach (%s); logging offline", err)
        return False
    has_key = bool(os.environ.get("WANDB_API_KEY"))
    netrc = Path.home() / ".netrc"
    if not has_key and netrc.exists():  # `wandb login` writes the server's host there
        has_key = host in netrc.read_text(errors="ignore")
    if not has_key:
        return False
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError:
        return False
    return True


def wandb_run_id(run_dir: Path) -> str:
    """The wandb run id of the run in ``run_dir``: made at its start, kept in its
    ``wandb_run_id`` file (written atomically), the same on every resume."""
    path = Path(run_dir) / "wandb_run_id"
    if path.exists():
        return path.read_text().strip()
    run_id = uuid.uuid4().hex[:12]
    write_atomic(path, run_id + "\n")
    return run_id


def make_logger(
    kind: str,
    run_dir: Path,
    exp_name: str,
    *,
    project: str = "ace-torchrl",
    group: str | None = None,
    job_type: str | None = None,
    config: Mapping[str, Any] | None = None,
    run_id: str | None = None,
) -> SafeLogger | None:
    """The TorchRL logger for ``kind`` (``None`` for ``"csv"``: metrics.csv suffices).

    ``run_id`` is wandb's run id: a resumed run passes its first one (:func:`wandb_run_id`),
    so that its history continues the same wandb run (TorchRL's ``WandbLogger`` resumes
    with ``resume="allow"``).
    """
    if kind not in LOGGERS:
        raise ConfigError(f"logger must be one of {list(LOGGERS)}, got {kind!r}")
    if kind == "csv":
        return None
    if kind == "tensorboard":
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise ConfigError(
                "logger='tensorboard' needs the tensorboard package: pip install tensorboard"
            ) from None
        from torchrl.record.loggers import TensorboardLogger

        logger = SafeLogger(TensorboardLogger(exp_name, log_dir=str(run_dir / "tensorboard")))
    else:
        if os.environ.get("WANDB_MODE", "").lower() == "disabled":  # the user's own switch
            _log.info("wandb: WANDB_MODE=disabled; metrics.csv only")
            return None
        experiment = _start_wandb(exp_name, run_dir, project, group, job_type, run_id)
        if experiment is None:
            return None
        logger = SafeLogger(experiment)
    if config is not None:
        logger.log_hparams(config)
    return logger


def _start_wandb(
    exp_name: str,
    run_dir: Path,
    project: str | None,
    group: str | None,
    job_type: str | None,
    run_id: str | None,
) -> Any:
    """TorchRL's ``WandbLogger``: online where wandb can be reached, else offline; ``None``
    (metrics.csv alone) where it cannot start at all.

    Offline is this run's own setting (``wandb.Settings(mode="offline")``), not the
    process's: TorchRL's ``offline=True`` sets ``WANDB_MODE``, which wandb's process-wide
    settings take in at their first setup, so one offline run (a network blip) made every
    later run of the process offline, and the user's own ``wandb.init`` after it."""
    import wandb

    from ace_torchrl.compat import WandbLogger

    offline = not wandb_online()
    if offline:
        _log.info("wandb: no account or no network; logging offline (sync later with `wandb sync`)")

    def start(offline: bool) -> WandbLogger:
        mode = {"mode": "offline"} if offline else {}
        return WandbLogger(
            exp_name,
            offline=False,  # (True would set WANDB_MODE for the process)
            save_dir=str(run_dir),
            id=run_id,
            project=project,
            group=group,
            job_type=job_type,
            log_env_packages=False,
            settings=wandb.Settings(init_timeout=60, silent=True, **mode),
        )

    try:
        experiment = start(offline)
    except Exception as err:  # a logger never stops a run: offline, then metrics.csv only
        if offline:
            _log.warning("wandb could not start (%s); metrics.csv only", err)
            return None
        _log.warning("wandb could not start online (%s); logging offline", err)
        try:
            experiment = start(True)
        except Exception as err2:
            _log.warning("wandb could not start offline either (%s); metrics.csv only", err2)
            return None
    return experiment


def quiet_torchrl_info() -> None:
    """Keep TorchRL's INFO lines (e.g. "Initialized LazyTensorStorage") off the console.

    They are printed to stdout in the middle of the progress bar (and, from a sweep's
    worker processes, between its lines). Warnings and errors still
    show; an explicit ``RL_LOGGING_LEVEL`` in the environment is left as the user set it.
    """
    if "RL_LOGGING_LEVEL" in os.environ:
        return
    torchrl_logger = logging.getLogger("torchrl")
    if torchrl_logger.getEffectiveLevel() < logging.WARNING:
        torchrl_logger.setLevel(logging.WARNING)
