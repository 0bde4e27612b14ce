"""Every example runs (with tiny settings), as TorchRL's sota scripts are smoke-tested."""

from __future__ import annotations

import json
import runpy
import warnings
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_every_example_is_covered():
    assert {p.name for p in EXAMPLES.glob("*.py")} == {
        "dynamic_env_demo.py",
        "components_in_torchrl.py",
        "benchmarl_ace.py",  # tests/test_benchmarl.py runs it (it needs BenchMARL)
    }


@pytest.mark.parametrize("backend", ["vmas", "mpe"])
def test_dynamic_env_demo(tmp_path, capsys, backend):
    args = ["--backend", backend, "--episodes", "24", "--num-envs", "4", "--out", str(tmp_path)]
    namespace = runpy.run_path(str(EXAMPLES / "dynamic_env_demo.py"), run_name="demo")
    summary = namespace["main"](args)
    out = capsys.readouterr().out
    assert "scheduled change -> phase 1" in out
    assert set(summary) == {0, 1}
    x_hi, y_hi = summary[0]["agent"][2:]  # ablation: prey boxed in phase 0 ...
    assert x_hi <= -0.5 and y_hi <= -0.5
    assert summary[1]["agent"][2] > -0.5  # ... and anywhere after the change
    assert (tmp_path / "ablation_phases.png").stat().st_size > 10_000


def test_components_in_torchrl(capsys):
    namespace = runpy.run_path(str(EXAMPLES / "components_in_torchrl.py"), run_name="example")
    with warnings.catch_warnings():  # torchrl 0.15's collector warns about unset transforms
        warnings.filterwarnings("error", message=".*auto_register_policy_transforms")
        last = namespace["main"](["--episodes", "60", "--num-envs", "10"])
    out = capsys.readouterr().out
    assert "phase 1  screening True" in out  # the hook fired and ES started
    assert set(last) == {"adversary", "agent"}


def test_env_benchmark_runs_and_prints_its_json(capsys):
    """Not a timing test: the script keeps working and reports every field it promises."""
    bench = runpy.run_path(str(EXAMPLES.parent / "benchmarks" / "bench_envs.py"), run_name="bench")
    bench["main"](
        [
            *("--json", "--vmas-envs", "8", "--mpe-envs", "2", "--steps", "25", "--rounds", "1"),
            *("--mpe-run-envs", "4", "--mpe-run-rounds", "1"),  # the default, 500 worlds: minutes
        ]
    )
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in (
        "vmas_raw_steps_per_s",
        "vmas_ours_steps_per_s",
        "vmas_ratio",
        "mpe_raw_steps_per_s",
        "mpe_ours_steps_per_s",
        "mpe_ratio",
        "mpe_num_envs",
    ):
        assert result[key] > 0, key


def test_sampler_benchmark_runs_and_prints_its_json(capsys):
    bench = runpy.run_path(
        str(EXAMPLES.parent / "benchmarks" / "bench_samplers.py"), run_name="bench"
    )
    bench["main"](
        [
            "--json",
            "--capacity",
            "4000",
            "--batch",
            "64",
            "--rounds",
            "1",
            "--calls",
            "5",
            "--rb-calls",
            "2",
        ]
    )
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for state in ("not_screening", "screening_run", "screening_wrapped", "screening_scattered"):
        assert result[f"sampler_{state}_ratio"] > 0 and result[f"buffer_{state}_ratio"] > 0
