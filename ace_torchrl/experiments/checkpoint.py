"""Atomic checkpoints in a run directory.

A checkpoint is a directory ``checkpoints/ckpt-<episodes>``. It is written in full under a
temporary name (``checkpoints/.tmp-...``), every file and the directory fsync'ed, a
``COMPLETE`` marker written last, and only then renamed into place (a rename is atomic on
POSIX); the previous checkpoint is deleted only after that. A process killed at any moment
therefore leaves the newest *complete* checkpoint loadable, and at most a stale temporary
directory, which the next write or resume removes.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "CheckpointError",
    "check_writable_dir",
    "latest_checkpoint",
    "lock_run_dir",
    "unlock_run_dir",
    "write_checkpoint",
]

MARKER = "COMPLETE"


def check_writable_dir(root: Path, name: str) -> None:
    """Refuse (``ConfigError``, naming ``name``) a ``root`` that could not be made and written
    as a directory; it only reads.

    Its nearest existing part must be a directory this process may write: checked before
    any work, so that a file given for a directory is refused before, not after, the work.

    Examples:
        >>> import tempfile
        >>> check_writable_dir(Path(tempfile.mkdtemp()) / "new" / "dir", "out")
        >>> check_writable_dir(Path("/dev/null/x"), "out")
        Traceback (most recent call last):
        ace_torchrl.experiments.config.ConfigError: out='/dev/null/x' cannot be a directory: '/dev/null' is a file
    """
    from ace_torchrl.experiments.config import ConfigError

    nearest = next(p for p in (root, *root.parents) if p.exists() or p == p.parent)
    if not nearest.is_dir():
        raise ConfigError(f"{name}={str(root)!r} cannot be a directory: {str(nearest)!r} is a file")
    if not os.access(nearest, os.W_OK | os.X_OK):
        raise ConfigError(f"{name}={str(root)!r} is not writable ({str(nearest)!r})")


class CheckpointError(RuntimeError):
    """Writing or reading a checkpoint failed; the message says what and where."""


def lock_run_dir(run_dir: Path) -> int | None:
    """Hold ``run_dir``'s lock (``RUN_DIR/.lock``, an exclusive ``flock``) for this process, or
    raise ``BlockingIOError`` naming the process that holds it. The lock ends with
    :func:`unlock_run_dir` or with the process, however it ends. ``None`` where ``fcntl`` does
    not exist (no lock there).

    Two processes training one run directory at once (a ``resume`` beside a live run, two
    sweeps over one tree) would otherwise both run it to the end, racing on its files.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX
        return None
    fd = os.open(run_dir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise BlockingIOError(
            errno.EWOULDBLOCK,
            f"{str(run_dir)!r} is in use by another process (pid {holder}): let it finish, "
            "or stop it first",
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    return fd


def unlock_run_dir(fd: int | None) -> None:
    """Give up a lock :func:`lock_run_dir` took (``None``: nothing to give up)."""
    if fd is not None:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    for dirpath, _, files in os.walk(root):
        for name in files:
            with open(Path(dirpath) / name, "rb") as f:
                os.fsync(f.fileno())
        _fsync_dir(Path(dirpath))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def checkpoints(run_dir: Path) -> list[Path]:
    """The complete checkpoints of a run, oldest first."""
    root = Path(run_dir) / "checkpoints"
    if not root.exists():
        return []
    found = [  # ckpt-<episodes> only: a copy someone named ckpt-backup is not one of the run's
        p
        for p in root.glob("ckpt-*")
        if re.fullmatch(r"ckpt-\d+", p.name) and p.is_dir() and (p / MARKER).exists()
    ]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest complete checkpoint, ``None`` if there is none."""
    found = checkpoints(run_dir)
    return found[-1] if found else None


def clean_temporary(run_dir: Path) -> None:
    """Remove what an interrupted write left behind. A checkpoint set aside for a rewrite of
    its episode (``.old-ckpt-*``) goes back in place if the new one never arrived."""
    root = Path(run_dir) / "checkpoints"
    for old in sorted(root.glob(".old-ckpt-*")) if root.exists() else []:
        final = root / old.name.removeprefix(".old-").rsplit("-", 1)[0]
        if not final.exists() and (old / MARKER).exists():
            os.rename(old, final)
        else:
            shutil.rmtree(old, ignore_errors=True)
    for tmp in root.glob(".tmp-*") if root.exists() else []:
        shutil.rmtree(tmp, ignore_errors=True)


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``path`` whole or not at all, and durably: a temporary file beside it,
    ``fsync``'ed, renamed over ``path``, then the directory ``fsync``'ed (so a power loss
    leaves the old file or the new one, never an empty one). On a failure (a full disk,
    say) the temporary file is removed and the error raised."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data if isinstance(data, bytes) else data.encode())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # in place already; a directory that cannot be
        _fsync_dir(path.parent)  # opened for fsync (Windows) is left as the OS keeps it


def remove_checkpoint(path: Path) -> None:
    """Delete a checkpoint directory so that no kill leaves half of it looking complete: it
    is renamed to a temporary name first (which :func:`clean_temporary` removes), then
    deleted. (``rmtree`` alone may delete its files before its ``COMPLETE`` marker.)"""
    doomed = path.with_name(f".tmp-del-{path.name}-{os.getpid()}")
    try:
        os.rename(path, doomed)
    except FileNotFoundError:
        return
    shutil.rmtree(doomed, ignore_errors=True)


def remove_checkpoints(run_dir: Path) -> None:
    """Delete every checkpoint of a run, each as :func:`remove_checkpoint` does, then the
    ``checkpoints`` directory."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return
    for path in sorted(root.glob("ckpt-*")):
        remove_checkpoint(path)
    shutil.rmtree(root, ignore_errors=True)


def io_reason(err: Exception) -> str:
    """An I/O error in a few words: "the disk is full", or its own message (another error:
    its type and message, e.g. a file damaged past parsing)."""
    if not isinstance(err, OSError):
        return f"{type(err).__name__}: {err}"
    return "the disk is full" if err.errno == errno.ENOSPC else err.strerror or str(err)


def write_checkpoint(
    run_dir: Path, episodes: int, fill: Callable[[Path], None], *, keep: int = 1
) -> Path:
    """Write ``checkpoints/ckpt-<episodes>`` atomically; ``fill(tmp_dir)`` writes its files.

    Keeps the ``keep`` newest complete checkpoints. Raises :class:`CheckpointError` on any
    I/O failure (full disk, unwritable directory), leaving earlier checkpoints untouched.
    """
    root = Path(run_dir) / "checkpoints"
    final = root / f"ckpt-{episodes:09d}"
    tmp = root / f".tmp-ckpt-{episodes:09d}-{os.getpid()}"
    try:
        root.mkdir(parents=True, exist_ok=True)
        clean_temporary(run_dir)
        tmp.mkdir()
        fill(tmp)
        (tmp / MARKER).write_text(str(episodes))
        _fsync_tree(tmp)
        displaced = None
        if final.exists():  # a re-written checkpoint of the same episode (e.g. after resume):
            displaced = root / f".old-{final.name}-{os.getpid()}"  # set aside, not deleted,
            os.rename(final, displaced)  # until the new one is in place (clean_temporary)
        os.rename(tmp, final)
        _fsync_dir(root)
        if displaced is not None:
            shutil.rmtree(displaced, ignore_errors=True)
    except (OSError, RuntimeError) as err:  # torch.save's writer fails with RuntimeError
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(err, OSError):
            reason = io_reason(err)
        else:
            reason = (
                f"{str(err).splitlines()[0] if str(err) else 'RuntimeError'}; is the disk full?"
            )
        raise CheckpointError(
            f"could not write checkpoint {final} ({reason}); the previous checkpoint is intact"
        ) from err
    for old in checkpoints(run_dir)[:-keep]:
        remove_checkpoint(old)
    return final
