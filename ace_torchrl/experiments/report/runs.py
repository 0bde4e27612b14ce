"""Reading a tree of runs for a report: each run's config, curves and summary, and the check
that every run followed the same protocol."""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from ace_torchrl.experiments.config import (
    BOOKKEEPING_FIELDS,
    ConfigError,
    aw_settings,
    buffer_settings,
)
from ace_torchrl.experiments.records import read_diverged

__all__ = [
    "PROTOCOL_FIELDS",
    "TEAMS",
    "RunRecord",
    "check_fits_tree",
    "load_runs",
    "method_differences",
    "method_fields",
    "read_tree_configs",
]

TEAMS = ("hunters", "prey")
#: The config fields every run of one report must share (a method's own options aside):
#: the environment, the reward, the evaluation, MADDPG and its exploration.
PROTOCOL_FIELDS: tuple[str, ...] = (
    "preset",
    "backend",
    "reward",
    "episodes",
    "num_envs",
    "max_steps",
    "env_options",
    "eval_every",
    "eval_episodes",
    "num_cells",
    "share_params",
    "lr_actor",
    "lr_critic",
    "gamma",
    "tau",
    "batch_size",
    "buffer_size",
    "update_every",
    "updates_per_round",
    "learning_starts",
    "max_grad_norm",
    "noise",
    "noise_sigma_init",
    "noise_sigma_end",
    "noise_anneal_fraction",
)
_ABSENT = "<absent: a run from before this field existed>"


@dataclass
class RunRecord:
    """One run directory: its config, curves and summary, or why it cannot be used.

    ``eval`` is the deterministic evaluation curve (``episodes``, ``hunters``, ``prey``) the
    metrics read; ``train`` the training returns under exploration noise; ``aw`` the AW
    weight quantiles per team over the run (``aw_weight_*`` columns; empty without AW).

    Examples:
        >>> rec = RunRecord(Path("runs/ablation/ma-d/seed0"), "ma-d", 0)
        >>> rec.usable, rec.changes  # no problem recorded, no summary read yet
        (True, [])
        >>> RunRecord(Path("x/seed1"), "ma-d", 1, problem="partial: no summary.json").usable
        False
    """

    path: Path
    label: str
    seed: int | None
    config: dict[str, Any] = field(default_factory=dict)
    eval: dict[str, np.ndarray] = field(default_factory=dict)
    train: dict[str, np.ndarray] = field(default_factory=dict)
    aw: dict[str, np.ndarray] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    problem: str = ""
    #: ``diverged.json`` of a run that stopped on a non-finite value (no ``summary.json``)
    diverged: dict[str, Any] | None = None

    @property
    def usable(self) -> bool:
        return not self.problem

    @property
    def changes(self) -> list[int]:
        return [c["episode"] for c in (self.summary or {}).get("changes", [])]

    def segments(self) -> list[tuple[int, int]]:
        """``(start, end)`` of every phase: the first from episode 0."""
        bounds = [0, *self.changes, int(self.summary["episodes"])]
        return list(itertools.pairwise(bounds))


class _NotANumber(ValueError):
    """A ``metrics.csv`` cell that is no number (a tail cut by a crash, say)."""


def _column(rows: list[dict[str, str]], key: str) -> np.ndarray:
    try:
        return np.array([float(r.get(key) or "nan") for r in rows])
    except ValueError as err:
        raise _NotANumber(f"{key}: {err}") from None


def _read_run(path: Path, label: str) -> RunRecord:
    seed = int(path.name[4:]) if path.name.startswith("seed") and path.name[4:].isdigit() else None
    rec = RunRecord(path, label, seed)
    try:
        rec.config = json.loads((path / "config.json").read_text())
    except FileNotFoundError:
        rec.problem = "corrupt: no config.json"
        return rec
    except json.JSONDecodeError as err:
        rec.problem = f"corrupt: config.json is not JSON ({err.msg})"
        return rec
    if not isinstance(rec.config, dict):
        rec.problem = f"corrupt: config.json holds a {type(rec.config).__name__}, not an object"
        rec.config = {}
        return rec
    try:
        with open(path / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
    except (OSError, ValueError, csv.Error) as err:  # missing, a folder, not text
        rec.problem = f"corrupt: metrics.csv unreadable ({err})"
        return rec
    try:
        return _read_curves(rec, rows, path, seed)
    except _NotANumber as err:
        rec.problem = f"corrupt: metrics.csv holds a value that is not a number ({err})"
        return rec


def _read_curves(
    rec: RunRecord, rows: list[dict[str, str]], path: Path, seed: int | None
) -> RunRecord:
    need = ("episodes", "hunters_return", "prey_return", "eval_TT_hunters")
    if not rows or any(k not in rows[0] for k in need):
        rec.problem = "corrupt: metrics.csv lacks episodes, returns or the evaluation curve"
        return rec
    episodes = _column(rows, "episodes")
    if not np.isfinite(episodes).all():  # a row cut short by a crash, say
        rec.problem = "corrupt: metrics.csv has a row without its episode count"
        return rec
    rec.train = {
        "episodes": episodes,
        "hunters": _column(rows, "hunters_return"),
        "prey": _column(rows, "prey_return"),
    }
    evaluated = [r for r in rows if r.get("eval_TT_hunters")]
    rec.eval = {
        "episodes": _column(evaluated, "episodes"),
        "hunters": _column(evaluated, "eval_TT_hunters"),
        "prey": _column(evaluated, "eval_TT_prey"),
    }
    aw_keys = [k for k in rows[0] if k.startswith("aw_weight_q")]
    if aw_keys:
        rec.aw = {"episodes": episodes, **{k: _column(rows, k) for k in aw_keys}}
    try:
        rec.summary = json.loads((path / "summary.json").read_text())
    except FileNotFoundError:
        rec.problem = f"partial: no summary.json ({int(episodes[-1])} episodes so far)"
        d = read_diverged(path)  # a damaged record ({}) still says it diverged
        if d is not None:
            rec.diverged = d
            rec.problem = (
                f"diverged: {d.get('what', '?')} at episode {d.get('episode', '?')}, after "
                f"{d.get('updates', '?')} updates; the runner stopped there (no summary.json)"
            )
    except ValueError:  # not JSON (a UnicodeDecodeError too: not text)
        rec.problem = "corrupt: summary.json is not JSON"
    if rec.summary is not None and not isinstance(rec.summary, dict):
        rec.problem = f"corrupt: summary.json holds a {type(rec.summary).__name__}, not an object"
        rec.summary = None
    elif rec.summary is not None and not isinstance(rec.summary.get("episodes"), int):
        rec.problem = "corrupt: summary.json gives no episode count ('episodes')"
    if rec.usable and len(rec.eval["episodes"]) == 0:
        rec.problem = "no evaluation curve (eval_every=0): the metrics need one"
    for curve in ("train", "eval"):  # rows merged or edited: k is read from their order
        if rec.usable and np.any(np.diff(getattr(rec, curve)["episodes"]) <= 0):
            rec.problem = f"corrupt: metrics.csv's {curve} rows are not in increasing episodes"
    for team in ("hunters", "prey"):
        bad = ~np.isfinite(rec.eval[team])
        if rec.usable and bad.any():  # a level from the points before it would be no level
            at = int(rec.eval["episodes"][bad][0])
            rec.problem = f"non-finite evaluation: eval_TT_{team} at episode {at}"
    recorded = rec.config.get("seed")
    if isinstance(recorded, int) and not isinstance(recorded, bool):
        if seed is not None and seed != recorded and rec.usable:
            rec.problem = f"its directory says seed {seed}, its config.json seed {recorded}"
        rec.seed = recorded  # the run's own record, not its directory's name
    elif seed is None and rec.usable:
        rec.problem = "no seed: neither its directory's name (seed<k>) nor config.json gives one"
    return rec


def _refuse_duplicate_seeds(records: list[RunRecord]) -> None:
    """Two usable runs of one label with one seed would overwrite each other in the report's
    per-seed tables: every one of them is marked unusable, named (none kept silently)."""
    by_seed: dict[tuple[str, int | None], list[RunRecord]] = {}
    for r in records:
        if r.usable:
            by_seed.setdefault((r.label, r.seed), []).append(r)
    for (label, seed), runs in by_seed.items():
        if len(runs) > 1:
            names = ", ".join(f"{label}/{r.path.name}" for r in runs)
            for r in runs:
                r.problem = f"seed {seed} is recorded by more than one run of {label}: {names}"


def _check_protocol(records: list[RunRecord], root: Path) -> None:
    """Refuse runs whose protocol fields differ, saying which runs differ and how."""
    for name in PROTOCOL_FIELDS:
        groups: dict[str, list[str]] = {}
        for r in records:
            if r.config:
                value = json.dumps(r.config.get(name, _ABSENT), sort_keys=True)
                groups.setdefault(value, []).append(f"{r.label}/{r.path.name}")
        if len(groups) > 1:
            detail = "; ".join(
                f"{name}={json.loads(v)!r}: {', '.join(runs[:6])}{' ...' if len(runs) > 6 else ''}"
                for v, runs in sorted(groups.items(), key=lambda kv: -len(kv[1]))
            )
            hint = " (use --beside for another backend)" if name == "backend" else ""
            raise ConfigError(
                f"the runs in {str(root)!r} used different protocols{hint}: {detail}; "
                "report them apart"
            )


#: Config fields the seeds of one label may differ in: the seed, where and how each ran
#: (bookkeeping; ``compile`` and ``device`` are reported as platforms), the code's schema.
_PER_SEED = BOOKKEEPING_FIELDS | {
    "seed",
    "checkpoint_every",
    "compile",
    "device",
    "schema",
    "resolved_schedule",
    "resolved_settings",  # read by method_fields, as the fields it resolves
}

#: The method options ``aw_settings`` and ``buffer_settings`` resolve (``None``: a default).
_RESOLVED = ("aw_mode", "aw_reward", "aw_m", "aw_stop", "es_min_window", "per_alpha", "per_beta")


def method_fields(config: dict[str, Any]) -> dict[str, Any]:
    """What a run's method computes beyond the protocol (a ``config.json``), ``None`` read as
    ``Run`` reads it, without the options its method does not read (AW's without AW, ES's
    window without screening, PER's exponents without PER)."""
    from ace_torchrl.experiments.methods import METHODS, unread_options

    out = {k: v for k, v in config.items() if k not in _PER_SEED and k not in PROTOCOL_FIELDS}
    view = SimpleNamespace(**{**dict.fromkeys((*_RESOLVED, "batch_size")), **config})
    out.update({**aw_settings(view), **buffer_settings(view)})  # type: ignore[arg-type]
    recorded = config.get("resolved_settings")
    if isinstance(recorded, dict):  # what the run read (a record from before: today's defaults)
        out.update(recorded)
    unread = unread_options(METHODS.get(config.get("method")), out)
    return {k: v for k, v in out.items() if k not in unread}


def method_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The fields in which two :func:`method_fields` differ, sorted."""
    return sorted(
        k
        for k in set(a) | set(b)
        if json.dumps(a.get(k, _ABSENT), sort_keys=True)
        != json.dumps(b.get(k, _ABSENT), sort_keys=True)
    )


def _check_labels(records: list[RunRecord], root: Path) -> None:
    """Refuse a label whose seeds ran different methods or method options (merged trees,
    records moved by hand), and a folder named after a method that holds another one's runs:
    a report pairs and judges each folder as one method, the bare names as those methods."""
    from ace_torchrl.experiments.methods import METHODS

    by_label: dict[str, list[RunRecord]] = {}
    for r in records:
        if r.config:
            by_label.setdefault(r.label, []).append(r)
    for label, runs in by_label.items():
        for r in runs:
            method = r.config.get("method")
            if label in METHODS and method is not None and method != label:
                raise ConfigError(
                    f"{label}/{r.path.name} in {str(root)!r} is a run of method {method!r}: "
                    f"a report reads the folder {label!r} as method {label!r}; move the run "
                    "under a folder of its own"
                )
        fields = [method_fields(r.config) for r in runs]
        differ = sorted({k for f in fields[1:] for k in method_differences(fields[0], f)})
        if differ:
            key = differ[0]
            values: dict[str, list[str]] = {}
            for r, f in zip(runs, fields, strict=True):
                values.setdefault(repr(f.get(key, _ABSENT)), []).append(r.path.name)
            detail = "; ".join(f"{key}={v}: {', '.join(names)}" for v, names in values.items())
            raise ConfigError(
                f"the seeds of {label!r} in {str(root)!r} ran different methods or options "
                f"({', '.join(differ)} differ; {detail}): a folder holds one method's seeds, "
                "so move the others under a folder of their own"
            )


def read_tree_configs(root: Path) -> dict[Path, dict[str, Any]]:
    """The readable ``config.json`` of every run under ``root`` (``<label>/seed<k>/``)."""
    out = {}
    for path in sorted(root.glob("*/seed*/config.json")):
        with contextlib.suppress(OSError, ValueError):  # a partial run: its own resume or
            config = json.loads(path.read_text())  # restart deals with it
            if isinstance(config, dict) and {"preset", "method", "seed"} <= set(config):
                out[path.parent] = config
    return out


def check_fits_tree(
    tree: dict[Path, dict[str, Any]], run_dir: Path, planned: dict[str, Any]
) -> None:
    """Refuse (``ConfigError``) a new run that a report of the tree would refuse beside the
    runs already there (``tree``: :func:`read_tree_configs`): other method options than its
    folder's seeds' (a sweep's options are not in its labels), or a seed ``s`` whose
    ``s +/- 10000`` runs there (one's evaluation env is seeded as the other's training env).
    ``planned`` is the run's config as ``config.json`` records it. Another protocol is left
    to the report, which names it: a sweep over a protocol field (``ma-d:lr_actor=1e-3``)
    is a sweep of its own."""
    from ace_torchrl.experiments.config import EVAL_SEED_OFFSET

    others = {d: c for d, c in tree.items() if d != run_dir}
    name = f"{run_dir.parent.name}/{run_dir.name}"
    beside = [(d, c) for d, c in others.items() if d.parent == run_dir.parent]
    if beside:
        d, saved = beside[0]
        ours, theirs = method_fields(planned), method_fields(saved)
        differ = method_differences(theirs, ours)
        if differ:
            key = differ[0]
            raise ConfigError(
                f"{name} would run {key}={ours.get(key)!r} beside {d.name}, which ran "
                f"{key}={theirs.get(key)!r} ({', '.join(differ)} differ): a report judges a "
                "folder as one method; give the run a label of its own "
                f"(--methods {planned.get('method')}:{key}=...)"
            )
    seed = planned.get("seed")
    for d, saved in others.items():
        if isinstance(seed, int) and saved.get("seed") in (
            seed + EVAL_SEED_OFFSET,
            seed - EVAL_SEED_OFFSET,
        ):
            raise ConfigError(
                f"{name}: seed {saved['seed']} runs in this tree ({d.parent.name}/{d.name}), "
                f"and seeds {EVAL_SEED_OFFSET} apart share worlds (one's evaluation env is "
                "seeded as the other's training env); leave this seed out"
            )


def _seed_order(seed_dir: Path) -> tuple[int, int | str]:
    """seed2 before seed10: runs in their seeds' order, so that a bootstrap over a method's
    runs resamples them in the order the report lists its seeds."""
    tail = seed_dir.name[len("seed") :]
    return (0, int(tail)) if tail.isdigit() else (1, tail)


def load_runs(runs_dir: str | Path, *, check_labels: bool = True) -> tuple[str, list[RunRecord]]:
    """The preset and every run under ``runs_dir`` (``<label>/seed<k>``).

    Raises ``ConfigError`` when there is no run, when the runs' protocols differ
    (:data:`PROTOCOL_FIELDS`: preset, backend, reward, evaluation, MADDPG settings), or
    when one label's seeds ran different methods or method options (a folder named after a
    method must hold that method's runs; ``check_labels=False`` leaves that to the caller:
    ``export_records`` checks the tree its export would leave).
    """
    root = Path(runs_dir)
    if not root.is_dir():
        what = "is not a directory" if root.exists() else "does not exist"
        raise ConfigError(f"runs directory {str(root)!r} {what}")
    records = [
        _read_run(seed_dir, label_dir.name)
        for label_dir in sorted(p for p in root.iterdir() if p.is_dir())
        for seed_dir in sorted(
            (p for p in label_dir.iterdir() if p.is_dir() and p.name.startswith("seed")),
            key=_seed_order,
        )
    ]
    if not records:
        raise ConfigError(
            f"runs directory {str(root)!r} holds no runs (expected <method>/seed<k>/)"
        )
    _check_protocol(records, root)
    if check_labels:
        _check_labels(records, root)
    _refuse_duplicate_seeds(records)
    presets = {r.config.get("preset") for r in records if r.config}
    if not presets:
        raise ConfigError(f"no readable run in {str(root)!r}")
    return presets.pop(), records
