"""Sweeps: many (method, seed) runs of one preset, locally in processes or on Ray.

A sweep lands in one run-directory tree, ``RUNS_DIR/<preset>/<label>/seed<k>``, where the
label is the method's name plus the values of any per-method overrides
(``ace-d:aw_mode=one_plus`` -> ``ace-d-one_plus``). Finished runs (``summary.json``) are skipped,
interrupted ones resumed from their newest checkpoint, ones that died before their first
checkpoint started again. With ``logger=wandb`` every run of a sweep shares one wandb group
(the preset), its job type is the method, its seed is in the config.
"""

from __future__ import annotations

import json
import os
import shutil
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ace_torchrl.experiments.checkpoint import (
    check_writable_dir,
    clean_temporary,
    lock_run_dir,
    unlock_run_dir,
)
from ace_torchrl.experiments.config import (
    BOOKKEEPING_FIELDS,
    RESUME_BOOKKEEPING,
    ConfigError,
    TrainConfig,
    aw_settings,
    buffer_settings,
    check_here,
    schema_difference,
    validate,
)
from ace_torchrl.experiments.methods import RESOLVED_RECORDS, check_settings_held, settings_moved
from ace_torchrl.experiments.records import DIVERGED_FILE, read_diverged
from ace_torchrl.experiments.run_env import check_envs
from ace_torchrl.experiments.sweep_local import SweepInterrupted, run_local
from ace_torchrl.experiments.sweep_spec import parse_methods, parse_seeds

__all__ = [
    "EXECUTORS",
    "RUN_MEMORY_MB",
    "Job",
    "SweepInterrupted",
    "check_jobs_here",
    "parse_methods",
    "parse_seeds",
    "plan",
    "resolve_workers",
    "run_sweep",
]

EXECUTORS = ("local", "ray")

#: Memory the default worker count sets aside per run: a paper-scale run (30,000 episodes,
#: the 1e6-transition buffer) peaks at 1.76-2.02 GB RSS (``docs/performance.md``).
RUN_MEMORY_MB = 2500


@dataclass
class Job:
    """One run of a sweep: its directory, its config and what to do with it."""

    run_dir: Path
    config: TrainConfig
    action: str  # "train", "resume", "skip"
    label: str = ""
    result: dict[str, Any] = field(default_factory=dict)


def plan(
    preset: str,
    methods: str,
    seeds: str,
    runs_dir: str | Path = "runs",
    **options: Any,
) -> list[Job]:
    """The jobs of a sweep, every config validated before anything runs.

    ``options`` are :class:`~ace_torchrl.experiments.TrainConfig` fields for every run.
    """
    _refuse_sweep_fields(options, "an option of every run")
    if not Path(runs_dir).is_dir():  # a file in its way: each run failed on it before
        check_writable_dir(Path(runs_dir), "runs_dir")
    jobs = []
    computes: dict[str, str] = {}  # what a run computes -> the label that runs it
    group = options.pop("wandb_group", None) or preset
    from ace_torchrl.experiments.report.runs import check_fits_tree, read_tree_configs

    root = Path(runs_dir) / preset
    tree = read_tree_configs(root)
    for label, method, overrides in parse_methods(methods):
        _refuse_sweep_fields(overrides, f"an option of method {label!r}")
        planned = []  # each seed's config, and the label its run is already under (or None)
        for seed in parse_seeds(seeds):
            config = TrainConfig(
                preset=preset,
                method=method,
                seed=seed,
                run_dir=str(root / label / f"seed{seed}"),
                progress=False,
                **{"wandb_group": group, **options, **overrides},  # a method's own group wins
            )
            validate(config)
            same = _what_it_computes(config)
            if computes.setdefault(same, label) != label:  # ace-d and ace-d:aw_mode=robust
                raise ConfigError(
                    f"methods: {computes[same]!r} and {label!r} are the same run (the "
                    "overrides give the defaults' values): keep one"
                )
            if (root / label / f"seed{seed}").exists():
                planned.append((config, label))
            else:  # the same run under another label (overrides in another order, say)
                planned.append((config, _label_in_tree(root, seed, same)))
        # the new seeds go beside the method's runs: under the label they are found under
        # where its own has none (one folder, which a report reads as one method)
        found = [where for _, where in planned if where is not None]
        home = label if (root / label).is_dir() or not found else found[0]
        for config, where in planned:
            where = where or home
            run_dir = root / where / f"seed{config.seed}"
            config = config.replace(run_dir=str(run_dir))
            action = _train_action(run_dir)
            if action != "skip":  # a finished run is only read: a read-only archive reruns
                check_writable_dir(run_dir, "a run's folder")  # a file at <runs_dir>/<preset>
            _check_same_run(run_dir, config, action)
            if action == "train":  # beside the tree's runs, as a report will read them
                recorded = _recorded(config)
                check_fits_tree(tree, run_dir, recorded)
                tree[run_dir] = recorded  # the sweep's own runs too
            jobs.append(Job(run_dir, config, action, where))
    # an env_options value make_tag_env refuses: here, not in every run's worker (exit 2)
    check_envs((j.config for j in jobs if j.action != "skip"), memory=False)
    return jobs


def _label_in_tree(root: Path, seed: int, same: str) -> str | None:
    """The label under which ``root`` (``RUNS_DIR/<preset>``) already holds the run that
    computes ``same`` (:func:`_what_it_computes`) for ``seed``, if any: a label depends on
    the order of its overrides and on the sweep's other methods, the run does not."""
    if not root.is_dir():
        return None
    for label_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        try:
            saved = json.loads((label_dir / f"seed{seed}" / "config.json").read_text())
        except (OSError, ValueError):  # none, or not a whole one
            continue
        schema = saved.get("schema") if isinstance(saved, dict) else None
        if not isinstance(schema, dict) or schema_difference(schema):
            continue  # another version's run: its own label's rerun says what to do
        if _saved_computes(saved) == same:
            return label_dir.name
    return None


def _saved_computes(saved: dict[str, Any]) -> str | None:
    """:func:`_what_it_computes` of a run's saved ``config.json`` (``None``: not a config
    this version reads)."""
    config = _saved_config(saved)
    if config is None:
        return None
    computed = json.loads(_what_it_computes(config))
    recorded = saved.get("resolved_settings")
    if isinstance(recorded, dict):  # what the run read, whatever this version's defaults are
        computed.update(recorded)
    return json.dumps(computed, sort_keys=True)


def _saved_config(saved: dict[str, Any]) -> TrainConfig | None:
    """A run's saved ``config.json`` as the config its resume reads (``None``: not a config
    this version reads)."""
    try:
        return TrainConfig.from_dict({k: v for k, v in saved.items() if k not in RESOLVED_RECORDS})
    except (ValueError, TypeError, AttributeError, KeyError):
        return None


def _what_it_computes(config: TrainConfig) -> str:
    """The config without its bookkeeping, its ``None`` fields read as ``Run`` reads them
    (AW's, the replay's, ``episodes`` the preset's count)."""
    out = {k: v for k, v in config.to_dict().items() if k not in BOOKKEEPING_FIELDS}
    if out.get("episodes") is None:
        from ace_torchrl.envs import get_preset

        out["episodes"] = get_preset(config.preset).schedule.num_episodes
    resolved = {**out, **aw_settings(config), **buffer_settings(config)}
    return json.dumps(resolved, sort_keys=True)


def check_jobs_here(jobs: Sequence[Job]) -> None:
    """:func:`~ace_torchrl.experiments.config.check_here` for every job a local sweep runs,
    and a ``buffer_size`` this machine cannot hold (each distinct env built once, one world)."""
    todo = [job.config for job in jobs if job.action != "skip"]
    for config in todo:
        check_here(config)
    check_envs(todo, memory=True)


def _train_action(run_dir: Path) -> str:
    """``skip`` a finished run or one that diverged, ``resume`` one with a checkpoint, else
    ``train`` it. A diverged run is final, as a report reads it: resumed, it plays its last
    good checkpoint's episodes again to the same non-finite value (a rerun of the sweep
    never finished), and its exported record alone was deleted and trained again."""
    from ace_torchrl.experiments.checkpoint import latest_checkpoint

    if (run_dir / "summary.json").exists() or (run_dir / DIVERGED_FILE).exists():
        return "skip"
    if (run_dir / "config.json").exists() and latest_checkpoint(run_dir) is not None:
        return "resume"
    return "train"


def skipped(run_dir: Path) -> dict[str, Any]:
    """The result of a job not run: its run finished, or diverged (what its
    ``DIVERGED_FILE`` says, under ``diverged``: ``ace-torchrl resume`` tries it again)."""
    diverged = read_diverged(run_dir)
    if diverged is not None and not (run_dir / "summary.json").exists():
        return {"ok": True, "skipped": True, "diverged": diverged}
    return {"ok": True, "skipped": True}


def _recorded(config: TrainConfig) -> dict[str, Any]:
    """``config`` as its run's ``config.json`` will record it (``episodes`` resolved)."""
    out = json.loads(json.dumps(config.to_dict()))
    if out.get("episodes") is None:
        from ace_torchrl.envs import get_preset

        out["episodes"] = get_preset(config.preset).schedule.num_episodes
    return out


def _check_same_run(run_dir: Path, config: TrainConfig, action: str) -> None:
    """Refuse to skip or resume a run that was started with other options (a rerun of the
    sweep with another ``--episodes``, say): its results would silently not be this sweep's."""
    path = run_dir / "config.json"
    if not path.exists():
        return
    try:
        saved = json.loads(path.read_text())
    except ValueError:
        return  # not a whole config: the run is restarted or its resume refuses it
    planned = _recorded(config)  # a run records the preset's count it resolved to
    changed = sorted(
        k
        for k, v in saved.items()
        if k in planned and k not in BOOKKEEPING_FIELDS and planned[k] != v
    )
    if changed:  # a None field read as Run reads it: ace-d's aw_mode is ace-d:aw_mode=robust's
        resolved = _saved_computes(saved)
        if resolved is not None:
            resolved, planned_resolved = json.loads(resolved), json.loads(_what_it_computes(config))
            changed = [k for k in changed if resolved.get(k) != planned_resolved.get(k)]
    detail = ", ".join(f"{k}: {saved[k]!r} -> {planned[k]!r}" for k in changed)
    moved = settings_moved(saved, config, skip=changed)  # a None read otherwise than the run
    if moved:
        detail = ", ".join(filter(None, (detail, moved)))
    if detail:
        raise ConfigError(
            f"{run_dir} holds a run started with other options ({detail}): delete it, or "
            "sweep into another --runs-dir"
        )
    own = _saved_config(saved) if action == "resume" else None  # as its resume reads it
    if own is not None:  # (None: not a config this version reads; the resume says why)
        check_settings_held(saved, own, run_dir)


#: The fields a sweep sets for each run itself, and the sweep option that sets them.
SWEEP_FIELDS = {
    "preset": "--preset",
    "method": "--methods",
    "seed": "--seeds",
    "run_dir": "--runs-dir",
    "progress": "none: a sweep's runs have no progress bar",
}


def _refuse_sweep_fields(options: dict[str, Any], where: str) -> None:
    clash = sorted(set(options) & set(SWEEP_FIELDS))
    if clash:
        how = "; ".join(f"{k}: {SWEEP_FIELDS[k]}" for k in clash)
        raise ConfigError(f"{clash} given as {where}, but the sweep sets them per run ({how})")


def _execute(action: str, config: dict[str, Any], threads: int) -> dict[str, Any]:
    """Run one job (in a worker process); returns its summary or its error."""
    import torch

    from ace_torchrl.experiments.recording import quiet_torchrl_info
    from ace_torchrl.experiments.runner import Run

    quiet_torchrl_info()  # a spawned worker imports torchrl afresh, at its INFO level
    torch.set_num_threads(threads)
    run_dir = Path(config["run_dir"])
    try:
        if run_dir.exists():  # a resume, or a train of a run that died before its first
            lock = lock_run_dir(run_dir)  # checkpoint; unless another process is running it
            try:  # looked at again under the lock: another sweep over this tree may have
                clean_temporary(run_dir)  # finished it, or checkpointed it, since (and a
                action = _train_action(run_dir)  # checkpoint set aside by a kill is back)
                if action == "skip":  # finished, or diverged, since the plan
                    result = {**skipped(run_dir), "pid": os.getpid()}
                    if "diverged" not in result:
                        result["summary"] = json.loads((run_dir / "summary.json").read_text())
                    return result
                if action == "train":
                    shutil.rmtree(run_dir)  # start again
            finally:
                unlock_run_dir(lock)
        if action == "resume":  # with this sweep's bookkeeping, which may differ
            run = Run.resume(  # at the thread count it ran at, whatever this sweep's is
                run_dir, bookkeeping={k: config[k] for k in RESUME_BOOKKEEPING}, match_threads=True
            )
        else:
            run = Run(TrainConfig.from_dict(config))
        return {"ok": True, "summary": run.run().summary, "pid": os.getpid()}
    except Exception as err:  # one failed run never stops a sweep
        return {
            "ok": False,
            "error": f"{type(err).__name__}: {err}",
            "traceback": traceback.format_exc(),
        }


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity where the OS reports one (a
    container's or ``taskset``'s limit), else ``os.cpu_count()``."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # no affinity call on this OS (macOS, Windows)
        return os.cpu_count() or 1


def available_memory_mb() -> int | None:
    """The memory the system can give new processes now (``MemAvailable`` in
    ``/proc/meminfo``), in MiB; ``None`` where the OS does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) // 1024
    except OSError:
        pass
    return None


def resolve_workers(
    workers: int | None,
    *,
    cores: int | None = None,
    memory_mb: int | None = None,
) -> tuple[int, int]:
    """``(workers, torch threads per run)`` for a local sweep.

    ``workers=None`` picks one worker per core, each run with one torch thread, as many as
    ``memory_mb`` (default: :func:`available_memory_mb`) holds at :data:`RUN_MEMORY_MB` a run,
    and at least one. Runs share no work, and one thread per run is the cheaper way to spend
    the cores: on 2 cores a two-run paper-scale sweep took 276 s with two one-thread workers
    against 348 s with one two-thread worker, with bit-identical results
    (``docs/performance.md``). An explicit ``workers`` is taken as given. The threads are
    ``cores // workers`` (default cores: :func:`usable_cores`).

    Examples:
        >>> resolve_workers(None, cores=8, memory_mb=64_000)
        (8, 1)
        >>> resolve_workers(None, cores=8, memory_mb=6_000)  # memory for two runs
        (2, 4)
        >>> resolve_workers(1, cores=8, memory_mb=64_000)
        (1, 8)
    """
    cores = usable_cores() if cores is None else cores
    if workers is None:
        memory_mb = available_memory_mb() if memory_mb is None else memory_mb
        workers = cores if memory_mb is None else min(cores, memory_mb // RUN_MEMORY_MB)
        workers = max(1, workers)
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ConfigError(f"workers must be >= 1 (an int), got {workers!r}")
    return workers, max(1, cores // workers)


def _lost(err: BaseException) -> dict[str, Any]:
    """The result of a Ray task whose worker died: the sweep goes on and says so."""
    return {
        "ok": False,
        "error": f"{type(err).__name__}: {err} (its worker process died, e.g. killed for "
        "memory; rerun the sweep to resume it from its last checkpoint)",
        "traceback": "".join(traceback.format_exception(err)),
    }


def run_sweep(
    jobs: Sequence[Job],
    *,
    executor: str = "local",
    workers: int | None = None,
    ray_address: str | None = None,
) -> list[Job]:
    """Run the jobs that are not finished; returns them with ``result`` filled in.

    ``local``: a process pool of ``workers`` (default: :func:`resolve_workers`'s, one per
    core as memory allows), each run with ``cores // workers`` torch threads. ``ray``: one
    Ray task per run (``ray.init()`` locally, or ``ray_address`` for a cluster; ``pip
    install ace-torchrl[ray]``). Ray runs as many at once as its cluster has CPUs for, each
    task asking for ``threads`` of them (``workers`` sets no limit there).
    """
    if executor not in EXECUTORS:
        raise ConfigError(f"executor must be one of {list(EXECUTORS)}, got {executor!r}")
    if executor == "local" and ray_address is not None:
        raise ConfigError(f"ray_address={ray_address!r} is a Ray option: use executor='ray'")
    workers, threads = resolve_workers(workers)
    todo = [j for j in jobs if j.action != "skip"]
    for job in jobs:  # a job run again (a retry of the failed ones) gets its new result
        job.result = skipped(job.run_dir) if job.action == "skip" else {}
    if not todo:
        return list(jobs)
    if executor == "local":
        check_jobs_here(todo)  # what this machine needs to run them, before any starts
        run_local(todo, workers, threads, _execute)
    else:
        try:
            import ray
        except ImportError:
            raise ConfigError("executor='ray' needs Ray: pip install 'ace-torchrl[ray]'") from None
        started = not ray.is_initialized()
        if started:
            try:
                ray.init(address=ray_address, include_dashboard=False, log_to_driver=False)
            except Exception as err:  # a malformed address, no cluster there, refused auth
                name = "ray_address" if ray_address is not None else "executor='ray'"
                raise ConfigError(
                    f"{name}: Ray could not start or connect ({type(err).__name__}: {err})"
                ) from None
        try:
            # one task per worker process, as a local sweep runs each in its own: a run's
            # memory is returned when it ends, its peak_rss_mb is its own, and nothing it set
            # in the process (WANDB_MODE, torch's threads) reaches the next run
            remote = ray.remote(num_cpus=threads, max_calls=1)(_execute)
            # each run's directory as this process finds it: a task's working directory is
            # its worker's, not this one's (the tree must be a filesystem every node mounts)
            refs = [
                remote.remote(
                    j.action,
                    j.config.replace(run_dir=str(Path(j.run_dir).absolute())).to_dict(),
                    threads,
                )
                for j in todo
            ]
            for job, ref in zip(todo, refs, strict=True):
                try:
                    job.result = ray.get(ref)
                except Exception as err:  # the task's worker died
                    job.result = _lost(err)
        finally:
            if started:
                ray.shutdown()
    return list(jobs)
