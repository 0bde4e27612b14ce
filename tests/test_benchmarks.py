"""The benchmark scripts' new fields: present, positive, computed from their own parts.

Not timing tests: tiny sizes, one round; they check that the scripts keep working and that
each derived figure is what its parts say.
"""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(script: str, args: list[str], capsys) -> dict:
    bench = runpy.run_path(str(BENCH / script), run_name="bench")
    bench["main"](["--json", *args])
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_sampler_benchmark_compares_with_torchrls_prioritized_sampler(capsys):
    result = _run(
        "bench_samplers.py",
        ["--capacity", "4000", "--batch", "64", "--rounds", "1", "--calls", "5", "--rb-calls", "2"],
        capsys,
    )
    assert result["sampler_prioritized_us"] > 0
    states = ("not_screening", "screening_run", "screening_wrapped", "screening_scattered")
    worst = max(result[f"sampler_{s}_us"] for s in states)
    assert result["prioritized_over_change_point"] == pytest.approx(
        result["sampler_prioritized_us"] / worst, rel=0.02
    )
