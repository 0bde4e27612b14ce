"""TorchRL's own replay-buffer tests with ChangePointSampler / ScreenedReplayBuffer substituted.

Runs ``test/rb`` of a TorchRL source checkout (not vendored: pass its path) once per
configuration of ``benchmarks/torchrl_rb/ace_rb_substitute.py`` (the pytest plugin that does
the substitution) and compares each run's failures with the baseline's (``random``: nothing
substituted, the same run otherwise)::

    python benchmarks/torchrl_rb_suite.py /path/to/pytorch-rl/test/rb --json
    python benchmarks/torchrl_rb_suite.py /path/to/rl/test/rb --modes random,cps --out DIR
    python benchmarks/torchrl_rb_suite.py /path/to/rl/test/rb -- -k ensemble   # pytest args

The last line is one JSON object: per configuration the tests run, failed (failures and
errors), failed and not failed in the baseline, the tests that built the substitute and how
many of those failed. ``--out`` keeps each run's log, per-test report and failure list.
``test_rb_distributed.py`` (Ray, RPC) is left out unless ``--with-distributed``: its buffers
live in other processes, which the substitution does not reach. Each test runs under
pytest-timeout (``--timeout``, default 300 s): a test that waits forever on a worker process
the substitute refused (e.g. a queue the worker never fills) is a counted failure, not a
hung suite.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent / "torchrl_rb"
# Ray and RPC tests build their buffers in processes of their own, which the plugin's
# substitution does not reach: they would measure TorchRL's classes only (and take most of the
# suite's time). ``--with-distributed`` runs them too.
DISTRIBUTED = "test_rb_distributed.py"
MODES = ("random", "cps", "cps-screening", "cps-screening-min1", "srb", "srb-screening")


def run_mode(tests: Path, mode: str, out: Path, pytest_args: list[str]) -> dict:
    """One pytest session over ``tests`` with the plugin in ``mode``: its per-test report."""
    report = out / f"{mode}.json"
    report.unlink(missing_ok=True)
    env = dict(os.environ, ACE_RB_SUBSTITUTE=mode, ACE_RB_REPORT=str(report))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(HERE), env.get("PYTHONPATH")) if p)
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        str(tests),
        "-p",
        "ace_rb_substitute",
        "-q",
        "-p",
        "no:cacheprovider",
        *pytest_args,
    ]
    t = time.perf_counter()
    with open(out / f"{mode}.log", "w") as log:
        subprocess.run(cmd, env=env, cwd=tests, stdout=log, stderr=subprocess.STDOUT)
    if not report.exists():
        raise RuntimeError(f"pytest wrote no report in mode {mode!r}; see {out / f'{mode}.log'}")
    return {"tests": json.loads(report.read_text()), "seconds": time.perf_counter() - t}


def summarize(runs: dict[str, dict]) -> dict:
    """Per mode: counts, and the failures the baseline (``random``) run does not have."""
    base = runs.get("random")
    base_failed = (
        {t for t, r in base["tests"].items() if r["outcome"] == "failed"} if base else set()
    )
    summary = {}
    for mode, run in runs.items():
        tests = run["tests"]
        failed = {t for t, r in tests.items() if r["outcome"] == "failed"}
        built = {t for t, r in tests.items() if r.get("built")}
        summary[mode] = {
            "tests": len(tests),
            "failed": len(failed),
            "failed_not_in_baseline": len(failed - base_failed),
            "built": len(built),
            "failed_among_built": len(failed & built),
            "seconds": None if run["seconds"] is None else round(run["seconds"], 1),
        }
    return summary


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tests", type=Path, help="TorchRL's test/rb folder")
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--out", type=Path, default=None, help="keep logs, reports, failure lists")
    p.add_argument("--json", action="store_true")
    p.add_argument("--with-distributed", action="store_true", help=f"also run {DISTRIBUTED}")
    p.add_argument(
        "--timeout",
        type=float,
        default=300.0,
        help="seconds per test (pytest-timeout) before it fails as hung; 0: no limit",
    )
    p.add_argument(
        "--reuse",
        action="store_true",
        help="a mode whose report is already in --out is read, not rerun (split a long run)",
    )
    argv = sys.argv[1:] if argv is None else list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)  # after --: pytest's own arguments
    args = p.parse_args(argv[:cut])
    args.pytest_args = argv[cut + 1 :]
    # pytest runs in the tests' folder: every path it is handed is absolute
    args.tests = args.tests.resolve()
    if args.out is not None:
        args.out = args.out.resolve()
    if not args.with_distributed:
        args.pytest_args.append(f"--ignore={args.tests / DISTRIBUTED}")
    if args.timeout < 0:
        p.error(f"--timeout must be >= 0 seconds, got {args.timeout}")
    if args.timeout:
        try:
            import pytest_timeout  # noqa: F401  (pytest loads it by its entry point)
        except ImportError:
            p.error("--timeout needs pytest-timeout (the dev extra); pass --timeout 0 without")
        args.pytest_args.append(f"--timeout={args.timeout:g}")
    modes = [m for m in args.modes.split(",") if m]
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        p.error(f"--modes: unknown {', '.join(unknown)} (choose from {', '.join(MODES)})")
    if not (args.tests / "conftest.py").exists() and not any(args.tests.glob("test_*.py")):
        p.error(f"tests: {args.tests} holds no test_*.py (TorchRL's test/rb folder?)")
    out = args.out or Path(tempfile.mkdtemp(prefix="torchrl_rb_"))
    out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for m in modes:
        done = out / f"{m}.json"
        if args.reuse and done.exists():
            runs[m] = {"tests": json.loads(done.read_text()), "seconds": None}
        else:
            runs[m] = run_mode(args.tests, m, out, args.pytest_args)
    base = runs.get("random", {"tests": {}})["tests"]
    for mode, run in runs.items():  # one line per failure: id, then its error's first line
        lines = [
            f"{t}\t{'new' if base.get(t, {}).get('outcome') != 'failed' else 'baseline'}\t{r['error']}\n"
            for t, r in sorted(run["tests"].items())
            if r["outcome"] == "failed"
        ]
        (out / f"{mode}.failed").write_text("".join(lines))
    summary = summarize(runs)
    print(json.dumps({"torchrl_rb": summary, "out": str(out)}))
    return summary


if __name__ == "__main__":
    main()
