"""Run records: the small files of finished runs, kept (in git) apart from their checkpoints.

A finished run's record is its ``config.json``, ``metrics.csv`` and ``summary.json`` (tens of
kilobytes; its checkpoints are gigabytes). They are everything
:func:`~ace_torchrl.experiments.report.build_report` reads, and a sweep skips a run whose
``summary.json`` exists, so exported records let a report be rebuilt anywhere and let a
sweep go on elsewhere, on another day or machine, from the runs that are done::

    ace-torchrl export-records runs/continuous_2 --out reports/continuous_2/runs
    cp -r reports/continuous_2/runs/. runs/continuous_2/   # later, on a fresh machine
    ace-torchrl sweep --preset continuous_2 ... --runs-dir runs   # runs only the rest

Each ``summary.json`` carries the run's platform, so a report flags a seed whose methods
ran on different machines.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ace_torchrl.experiments.checkpoint import check_writable_dir, write_atomic
from ace_torchrl.experiments.config import ConfigError

__all__ = ["DIVERGED_FILE", "RECORD_FILES", "Exported", "export_records", "read_diverged"]

#: A run's record, in the order it is written: ``summary.json`` (what marks a run finished)
#: last, so an interrupted export never leaves a record that looks finished.
RECORD_FILES = ("config.json", "metrics.csv", "summary.json")
#: Written by a run that stopped on a non-finite reward, loss or gradient, in place of its
#: ``summary.json``: what turned non-finite, the episode and the update. Such a run's record
#: is exported too (``config.json``, ``metrics.csv``, this), so that a report rebuilt from
#: the records still lists the seed as diverged instead of losing it.
DIVERGED_FILE = "diverged.json"


def read_diverged(run_dir: str | Path) -> dict[str, Any] | None:
    """The ``DIVERGED_FILE`` of the run in ``run_dir`` (what, episode, updates), ``{}`` where
    it is damaged (the run still diverged), ``None`` where there is none."""
    path = Path(run_dir) / DIVERGED_FILE
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):  # not JSON, or not text
        return {}
    return record if isinstance(record, dict) else {}


@dataclass
class Exported:
    """What :func:`export_records` did, run by run (``<label>/seed<k>``)."""

    out: Path
    copied: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    unfinished: list[str] = field(default_factory=list)
    #: the diverged runs among ``copied`` and ``unchanged`` (their record ends in DIVERGED_FILE)
    diverged: list[str] = field(default_factory=list)


def export_records(runs_dir: str | Path, out: str | Path, *, overwrite: bool = False) -> Exported:
    """Copy the records of the finished runs under ``runs_dir`` (``<label>/seed<k>/``) to ``out``.

    A run that diverged (``DIVERGED_FILE``) is copied with it in place of ``summary.json``,
    so that a report on ``out`` still names its seed; other unfinished, partial or corrupt
    runs are listed in ``unfinished`` and not copied. A run
    already in ``out`` with the same files is left as it is; one with other files (a rerun)
    is refused unless ``overwrite``. Refused before anything is written (``ConfigError``):
    a ``runs_dir`` that holds no runs, ``out`` inside ``runs_dir`` or the reverse, and
    records in ``out`` of another preset or protocol than ``runs_dir``'s.

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> tree = Path(tempfile.mkdtemp()) / "ablation"
        >>> run = tree / "ma-d" / "seed0"
        >>> run.mkdir(parents=True)
        >>> _ = (run / "config.json").write_text(json.dumps({"preset": "ablation", "reward": "shaped"}))
        >>> _ = (run / "metrics.csv").write_text(
        ...     "episodes,hunters_return,prey_return,eval_TT_hunters,eval_TT_prey\\n500,1,2,3,4\\n")
        >>> _ = (run / "summary.json").write_text(json.dumps({"episodes": 500, "changes": []}))
        >>> (run / "checkpoints").mkdir()
        >>> done = export_records(tree, tree.parent / "records")
        >>> done.copied, sorted(p.name for p in (done.out / "ma-d" / "seed0").iterdir())
        (['ma-d/seed0'], ['config.json', 'metrics.csv', 'summary.json'])
        >>> export_records(tree, tree.parent / "records").unchanged
        ['ma-d/seed0']
    """
    from ace_torchrl.experiments.report.runs import _check_labels, _check_protocol, load_runs

    src, dst = Path(runs_dir), Path(out)
    check_writable_dir(dst, "out")
    _, records = load_runs(src)  # refuses a missing or empty tree, or mixed protocols
    a, b = src.resolve(), dst.resolve()
    if a == b or a in b.parents or b in a.parents:
        raise ConfigError(
            f"out: {str(dst)!r} and runs_dir {str(src)!r} must lie outside each other"
        )
    kept = [r for r in records if r.usable or r.diverged is not None]
    for r in kept:  # refused before anything is written (or read there)
        name = f"{r.label}/{r.path.name}"
        target = dst / r.label / r.path.name
        for place in (target.parent, target):
            if place.exists() and not place.is_dir():
                raise ConfigError(f"out: {str(place)!r} is a file where {name}'s folder goes")
            real = place.resolve()
            if place.is_symlink() or real == a or a in real.parents:
                raise ConfigError(  # with overwrite, it wrote into runs_dir's own records
                    f"out: {str(place)!r} is a link, or leads into runs_dir: an export writes "
                    "into folders of its own"
                )
    if dst.is_dir() and any(p.is_dir() for p in dst.iterdir()):
        try:
            _, existing = load_runs(dst, check_labels=False)  # checked with the export below
        except ConfigError as err:  # it names dst as a runs directory: it is the out one
            raise ConfigError(f"out: {err} (it holds folders, but no records)") from None
        _check_protocol([*existing, *records], dst)
        # a label's seeds, once exported: one method, one option set (a record this export
        # replaces does not count)
        new = {(r.label, r.path.name) for r in kept}
        _check_labels([*(e for e in existing if (e.label, e.path.name) not in new), *kept], dst)
    done = Exported(out=dst)
    done.unfinished = [
        f"{r.label}/{r.path.name} ({r.problem})"
        for r in records
        if not r.usable and r.diverged is None
    ]
    ends = ("summary.json", DIVERGED_FILE)  # what marks a record finished, or diverged
    plan = []
    for r in kept:
        name = f"{r.label}/{r.path.name}"
        target = dst / r.label / r.path.name
        files = RECORD_FILES if r.usable else (*RECORD_FILES[:-1], DIVERGED_FILE)
        data = {f: (r.path / f).read_bytes() for f in files}
        old = {
            f: (target / f).read_bytes() for f in {*RECORD_FILES, *ends} if (target / f).exists()
        }
        if r.diverged is not None:
            done.diverged.append(name)
        if old == data:
            done.unchanged.append(name)
            continue
        if any((target / f).exists() for f in ends) and not overwrite:
            raise ConfigError(
                f"out: {name} is already recorded in {str(dst)!r} with other files (a rerun?); "
                "pass overwrite=True (--overwrite) to replace it"
            )
        plan.append((name, target, data))
    for name, target, data in plan:
        target.mkdir(parents=True, exist_ok=True)
        for f in ends:  # replacing: unmark it finished (or diverged) first
            (target / f).unlink(missing_ok=True)
        for f, content in data.items():  # the marker last
            write_atomic(target / f, content)
        done.copied.append(name)
    return done
