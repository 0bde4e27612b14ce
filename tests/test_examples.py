"""Every example runs (with tiny settings), as TorchRL's sota scripts are smoke-tested."""

from __future__ import annotations

import json
import runpy
import warnings
from collections import Counter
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
def test_dynamic_env_demo(tmp_path, capsys, monkeypatch, backend):
    args = ["--backend", backend, "--episodes", "24", "--num-envs", "4", "--out", str(tmp_path)]
    namespace = runpy.run_path(str(EXAMPLES / "dynamic_env_demo.py"), run_name="demo")
    main = namespace["main"]
    started = Counter()  # episodes started per phase, read from the batches themselves

    class CountingCollector(namespace["Collector"]):
        def __iter__(self):
            for batch in super().__iter__():
                first = batch["step_count"].squeeze(-1) == 0
                started.update(batch["phase"].squeeze(-1)[first].tolist())
                yield batch

    monkeypatch.setitem(main.__globals__, "Collector", CountingCollector)
    summary = main(args)
    out = capsys.readouterr().out
    # ablation scaled to 24 episodes changes at 8: episodes 0-7 in phase 0, 8-23 in phase 1
    # (without the collector's reset the whole batch after the change played phase 0)
    assert dict(started) == {0: 8, 1: 16}
    assert "after 8 episodes: change -> phase 1 (scheduled at episode 8)" in out
    assert "played from episode 8 on" in out
    assert ": 8 episodes" in out and ": 16 episodes" in out
    assert set(summary) == {0, 1}
    x_hi, y_hi = summary[0]["agent"][2:]  # ablation: prey boxed in phase 0 ...
    assert x_hi <= -0.5 and y_hi <= -0.5
    assert summary[1]["agent"][2] > -0.5  # ... and anywhere after the change
    assert (tmp_path / "ablation_phases.png").stat().st_size > 10_000


def test_components_in_torchrl(capsys, monkeypatch):
    from torchrl.objectives import DDPGLoss

    namespace = runpy.run_path(str(EXAMPLES / "components_in_torchrl.py"), run_name="example")
    main = namespace["main"]
    noise = []

    class RecordedNoise(namespace["AdditiveGaussianModule"]):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            noise.append(self)

    monkeypatch.setitem(main.__globals__, "AdditiveGaussianModule", RecordedNoise)
    # one discount for the TD target and AW's return-to-go, as the runner's (0.99 against 0.95)
    gammas = {"td": set(), "aw": set()}
    make_estimator, add_returns = DDPGLoss.make_value_estimator, namespace["add_return_keys"]

    def estimator(self, *args, **kwargs):
        gammas["td"].add(kwargs["gamma"])
        return make_estimator(self, *args, **kwargs)

    def returns(batch, groups, *, gamma):
        gammas["aw"].add(gamma)
        return add_returns(batch, groups, gamma=gamma)

    monkeypatch.setattr(DDPGLoss, "make_value_estimator", estimator)
    monkeypatch.setitem(main.__globals__, "add_return_keys", returns)
    with warnings.catch_warnings():  # torchrl 0.15's collector warns about unset transforms
        warnings.filterwarnings("error", message=".*auto_register_policy_transforms")
        last = main(["--episodes", "60", "--num-envs", "10"])
    assert gammas["td"] == gammas["aw"] == {0.95}
    out = capsys.readouterr().out
    assert "phase 1  screening True" in out  # the hook fired and ES started
    assert set(last) == {"adversary", "agent"}
    # the exploration noise annealed over the run (it stayed at sigma_init when never stepped)
    assert len(noise) == 2
    for module in noise:
        assert float(module.sigma) == pytest.approx(float(module.sigma_end), abs=1e-3)


def test_components_in_torchrl_updates_with_fewer_than_four_worlds(monkeypatch):
    """`--num-envs 1..3` trained nothing: `num_envs // 4` updates a batch is 0."""
    import torch

    namespace = runpy.run_path(str(EXAMPLES / "components_in_torchrl.py"), run_name="example")
    steps = []
    adam_step = torch.optim.Adam.step

    def counted(self, *args, **kwargs):
        steps.append(1)
        return adam_step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", counted)
    namespace["main"](["--episodes", "8", "--num-envs", "2"])
    assert len(steps) > 0


def test_benchmarl_example_refuses_an_unknown_preset(capsys):
    """`--preset foo` ended in `KeyError: 'FOO'` after the parse; argparse refuses it now."""
    pytest.importorskip("benchmarl", reason="BenchMARL is installed in the low-end venv only")
    namespace = runpy.run_path(str(EXAMPLES / "benchmarl_ace.py"), run_name="example")
    with pytest.raises(SystemExit) as exit_info:
        namespace["main"](["--preset", "foo"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "--preset" in err and "'foo'" in err and "ablation" in err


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
