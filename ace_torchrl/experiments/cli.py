"""The ``ace-torchrl`` command line.

    ace-torchrl train --preset ablation --method ace-d --seed 0 --backend vmas \\
        [--episodes N] [--num-envs N] [--logger csv|wandb|tensorboard] [--device cpu|cuda] \\
        [--run-dir DIR] [--checkpoint-every N] [key=value ...]
    ace-torchrl resume RUN_DIR [--threads N]
    ace-torchrl sweep --preset P --methods ma-s,ma-d,es,aw,ace-d --seeds 0-4 \\
        [--executor local|ray] [--workers N] [--runs-dir DIR] [--backend vmas|mpe] \\
        [--episodes N] [--logger csv|wandb|tensorboard] [key=value ...]
    ace-torchrl report RUNS_DIR/<preset> [--out DIR] [--beside OTHER_RUNS_DIR]
    ace-torchrl report-index REPORTS_DIR
    ace-torchrl export-records RUNS_DIR/<preset> --out DIR [--overwrite]

Exit status: 0 done; 2 bad input (one line naming the option, before anything is built or
written); 1 a fault stopped the run (a NaN, an unwritable checkpoint: one line, the last
good checkpoint named); 130 / 143 SIGINT / SIGTERM (a checkpoint was written; the line says
how to resume; before a run trains, or in a plan or a report, nothing is lost and the line
says to run the same command again).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ace_torchrl._launch import named, raise_terminated, signum_of
from ace_torchrl.experiments.config import ConfigError, TrainConfig
from ace_torchrl.experiments.overrides import parse_overrides
from ace_torchrl.experiments.recording import quiet_torchrl_info

if TYPE_CHECKING:
    from ace_torchrl.experiments.sweep import Job

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    from ace_torchrl.envs import BACKENDS, PRESETS
    from ace_torchrl.experiments.methods import METHODS
    from ace_torchrl.experiments.recording import LOGGERS

    parser = argparse.ArgumentParser(prog="ace-torchrl", description="ACE-D experiments on TorchRL")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train one method on one preset")
    train.add_argument("--preset", default="ablation", choices=sorted(PRESETS))
    train.add_argument("--method", default="ace-d", choices=sorted(METHODS))
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--backend", default="vmas", choices=list(BACKENDS))
    train.add_argument("--episodes", type=int, default=None, help="scale the preset to N episodes")
    train.add_argument("--num-envs", type=int, default=None)
    train.add_argument("--logger", default="csv", choices=list(LOGGERS))
    train.add_argument("--device", default="cpu")
    train.add_argument("--run-dir", default=None)
    train.add_argument(
        "--checkpoint-every", type=int, default=None, help="episodes between checkpoints"
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="any TrainConfig field without an option of its own",
    )
    resume = sub.add_parser("resume", help="continue a run from its newest complete checkpoint")
    resume.add_argument("run_dir")
    resume.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: the count the run ran at, so that it computes the "
        "floats of the uninterrupted run; another count re-draws what follows)",
    )
    sweep = sub.add_parser(
        "sweep", help="many methods x seeds of one preset, skipping finished runs"
    )
    sweep.add_argument("--preset", required=True, choices=sorted(PRESETS))
    sweep.add_argument(
        "--methods", required=True, help="e.g. ma-s,ma-d,es,aw,ace-d or ace-d:aw_mode=paper_signed"
    )
    sweep.add_argument("--seeds", required=True, help="e.g. 0-4 or 0,2,5")
    sweep.add_argument("--executor", default="local", choices=["local", "ray"])
    sweep.add_argument("--workers", type=int, default=None)
    sweep.add_argument("--ray-address", default=None)
    sweep.add_argument("--runs-dir", default="runs")
    sweep.add_argument("--backend", default="vmas", choices=list(BACKENDS))
    sweep.add_argument("--episodes", type=int, default=None)
    sweep.add_argument("--logger", default="csv", choices=list(LOGGERS))
    sweep.add_argument("overrides", nargs="*", metavar="key=value", help="for every run")
    report = sub.add_parser("report", help="tables and figures from a tree of runs")
    report.add_argument("runs_dir", help="RUNS_DIR/<preset> (holding <method>/seed<k>/)")
    report.add_argument("--out", default=None, help="default: RUNS_DIR/<preset>/report")
    report.add_argument(
        "--beside", default=None, help="another tree reported beside (e.g. MPE runs)"
    )
    report.add_argument("--beside-label", default="beside")
    index = sub.add_parser(
        "report-index", help="REPORTS_DIR/README.md: the paper's claims by setting and change"
    )
    index.add_argument("reports_dir", help="holding <preset>/summary.json (ace-torchrl report)")
    export = sub.add_parser(
        "export-records",
        help="copy finished runs' config.json, metrics.csv, summary.json (no checkpoints)",
    )
    export.add_argument("runs_dir", help="RUNS_DIR/<preset> (holding <method>/seed<k>/)")
    export.add_argument("--out", required=True, help="e.g. reports/<preset>/runs")
    export.add_argument(
        "--overwrite", action="store_true", help="replace records that differ (reruns)"
    )
    parser.commands = {"train": train, "sweep": sweep}  # key=value between options: see main
    return parser


def _parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``parse_args``, with ``train``'s and ``sweep``'s key=value pairs allowed anywhere among
    their options (``train a=1 --seed 2 b=2``), as ``parse_intermixed_args`` allows; that
    cannot run on a parser with subcommands, so the subcommand's parser reads its own part."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args, _ = parser.parse_known_args(argv)
    command = parser.commands.get(args.command)
    if command is None:
        return parser.parse_args(argv)
    out = command.parse_intermixed_args(argv[argv.index(args.command) + 1 :])
    out.command = args.command
    return out


def _config(args: argparse.Namespace) -> TrainConfig:
    fields = {
        "preset": args.preset,
        "method": args.method,
        "seed": args.seed,
        "backend": args.backend,
        "episodes": args.episodes,
        "logger": args.logger,
        "device": args.device,
        "run_dir": args.run_dir,
        "progress": not args.no_progress,
    }
    if args.num_envs is not None:
        fields["num_envs"] = args.num_envs
    if args.checkpoint_every is not None:
        fields["checkpoint_every"] = args.checkpoint_every
    overrides = parse_overrides(args.overrides)
    # --num-envs and --checkpoint-every are fields only when given; as key=value, never
    _refuse_option_fields(overrides, [*fields, "num_envs", "checkpoint_every"])
    return TrainConfig(**fields, **overrides)


def _refuse_option_fields(overrides: dict, fields: Sequence[str]) -> None:
    """Refuse a key=value for a field that the command sets from one of its options."""
    clash = sorted(set(overrides) & set(fields))
    if clash:
        flags = ", ".join(_OPTION_OF.get(k, "--" + k.replace("_", "-")) for k in clash)
        raise ConfigError(f"{clash} given as key=value; use the --option form ({flags})")


#: The option that sets a config field, where it is not ``--<field-with-dashes>``.
_OPTION_OF = {"progress": "--no-progress"}

#: The config fields ``sweep`` sets from its own options (a ``preset=`` met ``plan``'s
#: parameter of that name: a TypeError traceback).
_SWEEP_OPTION_FIELDS = ("backend", "logger", "episodes", "preset")


def _print_summary(summary: dict) -> None:
    print(
        f"{summary['preset']} / {summary['method']} / seed {summary['seed']} on {summary['backend']}:"
    )
    print(
        f"  {summary['episodes']} episodes, {summary['env_steps']} env steps, {summary['updates']} updates in {summary['wall_s']:.1f} s"
    )
    for change in summary["changes"]:
        print(f"  change to phase {change['phase']} at episode {change['episode']}")
    for p in summary["phases"]:
        h, r = p["hunters_return_last10pct"], p["prey_return_last10pct"]
        h = "n/a" if h is None else f"{h:7.2f}"
        r = "n/a" if r is None else f"{r:7.2f}"
        print(
            f"  phase {p['phase']} ({p['name']}): {p['episodes']} episodes, last 10%: hunters {h}, prey {r}"
        )
    ev = summary.get("final_eval", {})
    if ev:
        print("  final evaluation (hunters first; T trained, R random):")
        for label, teams in ev.items():
            print(f"    {label}: hunters {teams['hunters']:7.2f}, prey {teams['prey']:7.2f}")


def _sweep(args: argparse.Namespace) -> int:
    from ace_torchrl.experiments.sweep import (
        check_jobs_here,
        parse_methods,
        plan,
        resolve_workers,
        run_sweep,
    )

    if args.executor == "local" and args.ray_address is not None:
        raise ConfigError("--ray-address is a Ray option: add --executor ray")
    options = parse_overrides(args.overrides)
    _refuse_option_fields(options, _SWEEP_OPTION_FIELDS)
    for _, _, overrides in parse_methods(args.methods):  # would silently beat the options
        _refuse_option_fields(overrides, _SWEEP_OPTION_FIELDS)
    options.update(backend=args.backend, logger=args.logger)
    if args.episodes is not None:
        options["episodes"] = args.episodes
    jobs = plan(args.preset, args.methods, args.seeds, args.runs_dir, **options)
    workers, threads = resolve_workers(args.workers)
    if args.executor == "local":  # this machine's refusals (device=cuda:7) before the plan's line
        check_jobs_here(jobs)
    todo = sum(j.action != "skip" for j in jobs)
    line = f"sweep: {len(jobs)} runs, {len(jobs) - todo} already finished, {todo} to run"
    if args.executor == "local":
        line += f"; {workers} worker(s), {threads} torch thread(s) each"
    print(line)
    interrupted = 0  # the signal that stopped the sweep
    try:
        run_sweep(jobs, executor=args.executor, workers=workers, ray_address=args.ray_address)
    except KeyboardInterrupt as err:  # the runs say how far they got; a rerun goes on from
        interrupted = signum_of(err)  # there (SIGTERM: SweepInterrupted)
    failed = [j for j in jobs if not j.result.get("ok")]
    for j in jobs:
        state = (
            _diverged_state(j)
            if j.result.get("diverged") is not None
            else "skipped"
            if j.result.get("skipped")
            else "ok"
            if j.result.get("ok")
            else "FAILED: " + j.result.get("error", "not run")
        )
        print(f"  {j.label}/seed{j.config.seed}: {state}")
    print(f"runs directory: {Path(args.runs_dir) / args.preset}")
    if interrupted:
        print("sweep interrupted: rerun the same command to finish it")
        return 128 + interrupted
    return 1 if failed else 0


def _diverged_state(job: Job) -> str:
    """A sweep's line for a run that diverged before (it is final: a report lists it)."""
    from ace_torchrl.experiments.checkpoint import latest_checkpoint

    d = job.result["diverged"]
    again = (
        f"`ace-torchrl resume {job.run_dir}` tries it again"
        if latest_checkpoint(job.run_dir) is not None
        else "delete its folder to train it again"
    )
    return (
        f"skipped: diverged ({d.get('what', '?')} at episode {d.get('episode', '?')}), kept "
        f"as the report lists it; {again}"
    )


def _report(args: argparse.Namespace) -> int:
    from ace_torchrl.experiments.checkpoint import check_writable_dir
    from ace_torchrl.experiments.report import build_report, write_report
    from ace_torchrl.experiments.report.runs import load_runs

    presets = [load_runs(t)[0] for t in (args.runs_dir, args.beside) if t]  # refused before
    if len(set(presets)) > 1:  # any report is built; a tree beside is of the same setting
        raise ConfigError(
            f"--beside {args.beside!r} holds runs of preset {presets[1]!r}, not "
            f"{presets[0]!r} (those in {args.runs_dir!r})"
        )
    out_dir = Path(args.out or Path(args.runs_dir) / "report")
    check_writable_dir(out_dir, "--out")  # before the reports are built, not after
    report = build_report(args.runs_dir)
    beside = None
    if args.beside:
        beside = build_report(args.beside)
        beside["label"] = args.beside_label
    out = write_report(report, out_dir, beside=beside)
    for claim in report["claims"]:
        reason = f" ({claim['reason']})" if claim["reason"] else ""
        print(f"change {claim['change']}: {claim['claim']}: {claim['verdict']}{reason}")
    if report["excluded"]:
        print(
            f"excluded: {', '.join(e['run'] + ' (' + e['problem'] + ')' for e in report['excluded'])}"
        )
    print(f"report written to {out}")
    return 0


def _report_index(args: argparse.Namespace) -> int:
    from ace_torchrl.experiments.report.index import write_index

    try:
        readme = write_index(args.reports_dir)
    except (FileNotFoundError, ValueError) as err:
        print(f"ace-torchrl: error: {err}", file=sys.stderr)
        return 2
    print(f"index written to {readme}")
    return 0


def _export_records(args: argparse.Namespace) -> int:
    from ace_torchrl.experiments.checkpoint import io_reason
    from ace_torchrl.experiments.records import export_records

    try:
        done = export_records(args.runs_dir, args.out, overwrite=args.overwrite)
    except OSError as err:  # a full disk, say: the records written so far are whole files
        print(f"ace-torchrl: error: export-records: {io_reason(err)}", file=sys.stderr)
        return 1
    print(
        f"records: {len(done.copied)} copied, {len(done.unchanged)} unchanged, "
        f"{len(done.unfinished)} unfinished (not copied)"
    )
    for name in done.diverged:
        print(f"  diverged (recorded, a report lists it): {name}")
    for name in done.unfinished:
        print(f"  unfinished: {name}")
    print(f"records directory: {done.out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = None
    installed = threading.current_thread() is threading.main_thread()
    if installed:  # (None: a handler set from C, which cannot be put back; the default is)
        previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        args = _parse(_parser(), argv)  # (the parser imports the envs: seconds)
        return _main(args)
    except KeyboardInterrupt as err:  # outside a run's own handler: building it, a plan, a report
        where = f"{args.command} stopped {_STOPPED[args.command]}; " if args else ""
        print(
            f"ace-torchrl: interrupted{named(err)}: {where}run the same command again",
            file=sys.stderr,
        )
        return 128 + signum_of(err)
    finally:
        if installed:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


_STOPPED = {  # where Ctrl-C outside a run's training loop leaves each command
    "train": "before training began",
    "resume": "before training went on",
    "sweep": "(a rerun skips the runs it finished)",
    "report": "before the report was complete",
    "report-index": "before the index was written",
    "export-records": "before every record was copied",
}


def _resume(args: argparse.Namespace):
    """``ace-torchrl resume``: at the thread count the run ran at, unless ``--threads``."""
    import torch

    from ace_torchrl.experiments.runner import Run

    if args.threads is not None:
        if args.threads < 1:
            raise ConfigError(f"--threads must be at least 1 (got {args.threads})")
        torch.set_num_threads(args.threads)
        return Run.resume(args.run_dir)  # warns where the run ran at another count
    before = torch.get_num_threads()
    run = Run.resume(args.run_dir, match_threads=True)
    if torch.get_num_threads() != before:
        print(
            f"ace-torchrl: resuming at {torch.get_num_threads()} torch thread(s), the count the "
            f"run ran at (not {before}; --threads N for another, which re-draws what follows)",
            file=sys.stderr,
        )
    return run


def _main(args: argparse.Namespace) -> int:
    from ace_torchrl.experiments.checkpoint import latest_checkpoint
    from ace_torchrl.experiments.runner import Interrupted, Run, TrainingError

    quiet_torchrl_info()  # after the import: torchrl sets its logger up when imported

    try:
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "report":
            return _report(args)
        if args.command == "report-index":
            return _report_index(args)
        if args.command == "export-records":
            return _export_records(args)
        run = Run(_config(args)) if args.command == "train" else _resume(args)
    except ConfigError as err:
        print(f"ace-torchrl: error: {err}", file=sys.stderr)
        return 2
    try:
        result = run.run()
    except Interrupted as err:
        print(f"ace-torchrl: interrupted: {err}", file=sys.stderr)
        return 128 + err.signum
    except KeyboardInterrupt as err:  # before the run's handler, or after it (a second signal)
        if (run.run_dir / "summary.json").exists():
            said = f" after the run finished; its records are in {run.run_dir}"
        elif latest_checkpoint(run.run_dir) is not None:
            said = f"; resume with: ace-torchrl resume {run.run_dir}"
        else:
            raise
        print(f"ace-torchrl: interrupted{named(err)}{said}", file=sys.stderr)
        return 128 + signum_of(err)
    except TrainingError as err:
        print(f"ace-torchrl: stopped: {err}", file=sys.stderr)
        return 1
    _print_summary(result.summary)
    print(f"run directory: {result.run_dir}")
    print(json.dumps({"run_dir": str(result.run_dir)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
