"""The runs ``bench_train.py`` makes in fresh processes, so that their memory and caches are
their own: the whole training loops (ours and the TorchRL reference), the cold compile, and
the real paper-scale ``ace-torchrl train`` run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# The whole loops run in fresh processes so that their memory and caches are their own.
OURS_LOOP = """
import json, sys, time, torch
from ace_torchrl.experiments.run_records import peak_rss_mb
torch.set_num_threads({threads})
from ace_torchrl.experiments import TrainConfig, Run
run = Run(TrainConfig(preset="ablation", method="ma-d", episodes={episodes}, num_envs={num_envs},
                      batch_size={batch}, buffer_size={buffer}, run_dir={run_dir!r}, progress=False,
                      learning_starts=min(25_600, {buffer}),  # the default, or the whole buffer
                      eval_every=0, checkpoint_every=0, keep_checkpoints=False))
start = time.perf_counter()
result = run.run()
wall = result.summary["wall_s"]
rows = [l.split(",") for l in open({run_dir!r} + "/metrics.csv").read().splitlines()]
head = rows[0]
rates = [float(r[head.index("env_steps_per_s")]) for r in rows[1:]]
print(json.dumps({{"env_steps": run.env_steps, "wall_s": wall, "updates": run.updates,
                  "collect_steps_per_s": sorted(rates)[len(rates) // 2],
                  "peak_rss_mb": peak_rss_mb()}}))
"""

REFERENCE_LOOP = """
import json, sys, torch
torch.set_num_threads({threads})
sys.path.insert(0, {here!r})
from torchrl_reference import run
from ace_torchrl.envs import make_tag_env
env = make_tag_env("vmas", num_envs={num_envs}, seed=0)
print(json.dumps(run(env, {steps}, batch_size={batch}, buffer_size={buffer},
                    learning_starts=min(25_600, {buffer}))))
"""


def run_json(code: str, env: dict | None = None) -> dict:
    """Run ``code`` in a fresh interpreter; the JSON object its last line prints."""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


# A machine's first compiled run: the first update's compile with an empty inductor cache.
_COLD = """
import json, sys, time, torch
torch.set_num_threads({threads})
sys.path.insert(0, {here!r})
from profile_update import build
from ace_torchrl.experiments.runner import minibatches
agent, rb = build({num_envs}, {batch}, compile=True)
sample = next(iter(minibatches(rb, 1, {batch})))
start = time.perf_counter()
agent.update(sample)
print(json.dumps({{"compile_cold_s": time.perf_counter() - start}}))
"""


def cold_compile_s(num_envs: int, batch: int, threads: int, cache: str | None = None) -> float:
    """Seconds of the first ``compile=True`` update in a fresh process with an empty
    inductor cache (what a machine's first compiled run pays; later runs find the cache).

    ``cache``: the inductor cache directory to use (default: a new temporary one).
    """
    code = _COLD.format(threads=threads, here=str(HERE), num_envs=num_envs, batch=batch)
    if cache is not None:
        return run_json(code, dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache))["compile_cold_s"]
    with tempfile.TemporaryDirectory() as tmp:
        return cold_compile_s(num_envs, batch, threads, tmp)


# The paper-scale run: the CLI's own entry point in a fresh process, which reports its peak
# RSS last (after the run and its final evaluation).
_PAPER = """
import json, sys
from ace_torchrl.experiments.cli import main
from ace_torchrl.experiments.run_records import peak_rss_mb
code = main({argv!r})
print(json.dumps({{"code": code,
                  "peak_rss_mb": peak_rss_mb()}}))
"""


# what the floor's model (``floors.update_flops``: 2x64 networks over the ablation preset's
# 3 + 3 agents and their observations, on the CPU; raw VMAS stepping) cannot price
_UNPRICED = ("num_cells", "backend", "preset", "updates_per_round", "env_options", "device")


def _paper_argv(extra: list[str], run_dir: str) -> list[str]:
    argv = ["train", "--preset", "ablation", "--method", "ma-d", "--seed", "0"]
    return [*argv, "--no-progress", "--run-dir", run_dir, *extra, "keep_checkpoints=false"]


def paper_scale_config(extra: list[str]):
    """The ``TrainConfig`` that :func:`paper_scale_run` with ``extra`` trains, resolved the
    way the CLI resolves it, before anything runs: the floor is priced at its batch size
    and its worlds (``num_envs`` for training, ``eval_episodes`` for evaluation). A field
    the floor's model cannot price is refused with a ``SystemExit`` naming it."""
    from ace_torchrl.experiments.cli import _config, _parse, _parser
    from ace_torchrl.experiments.config import ConfigError, TrainConfig, validate

    placeholder = "<the benchmark's>"
    try:
        config = _config(_parse(_parser(), _paper_argv(extra, placeholder)))
        validate(config)
    except ConfigError as err:
        raise SystemExit(f"bench_train: --paper-args: {err}") from None
    if config.run_dir != placeholder:
        raise SystemExit("bench_train: --paper-args sets --run-dir; use --paper-run-dir")
    default = TrainConfig(preset="ablation", method="ma-d")
    for name in _UNPRICED:
        if getattr(config, name) != getattr(default, name):
            raise SystemExit(
                f"bench_train: --paper-args sets {name}={getattr(config, name)!r}; the "
                f"floor prices only {name}={getattr(default, name)!r}"
            )
    return config


def paper_scale_run(extra: list[str], threads: int, keep: str | None = None) -> dict:
    """A real ``ace-torchrl train`` run of ma-d on the ablation preset; wall, RSS, counts.

    ``keep``: a run directory to write (and keep) the run in, instead of a temporary one.
    """
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(keep) if keep else Path(tmp) / "run"
        argv = _paper_argv(extra, str(run_dir))
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        start = time.perf_counter()
        out = subprocess.run(
            [sys.executable, "-c", _PAPER.format(argv=argv)],
            capture_output=True,
            text=True,
            check=True,
            env=env,
        )
        wall = time.perf_counter() - start
        info = json.loads(out.stdout.strip().splitlines()[-1])
        if info["code"] != 0:
            raise RuntimeError(f"the paper-scale run failed: {out.stderr[-2000:]}")
        summary = json.loads((run_dir / "summary.json").read_text())
        eval_steps = _eval_env_steps(run_dir)
    return {
        "wall_s": wall,
        "train_s": summary["wall_s"],
        "peak_rss_mb": info["peak_rss_mb"],
        "updates": summary["updates"],
        "env_steps": summary["env_steps"],
        "episodes": summary["episodes"],
        "eval_env_steps": eval_steps,
    }


def _eval_env_steps(run_dir: Path) -> int:
    """Env steps the run's evaluations made: each curve point and the final cross-play
    (every pairing) is one episode in each of ``eval_episodes`` worlds."""
    import csv

    from ace_torchrl.experiments.evaluation import PAIRINGS

    config = json.loads((run_dir / "config.json").read_text())
    with open(run_dir / "metrics.csv", newline="") as f:
        points = sum(1 for row in csv.DictReader(f) if row.get("eval_TT_hunters"))
    return (points + len(PAIRINGS)) * config["eval_episodes"] * config["max_steps"]
