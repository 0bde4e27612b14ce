"""benchmarks/torchrl_rb_suite.py: TorchRL-style tests, run with our components substituted.

A tiny stand-in for TorchRL's ``test/rb`` (written here, nothing of TorchRL's copied) whose
tests pass only with TorchRL's own classes: each substitution must make exactly the tests
that see the substituted class fail, and the counts must say which failures are new.
"""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"

STAND_IN = """
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data import PrioritizedSampler

from ace_torchrl.data import ChangePointSampler, ScreenedReplayBuffer


def test_sampler_is_torchrls():
    assert not isinstance(RandomSampler(), ChangePointSampler)


def test_default_sampler_is_torchrls():
    assert not isinstance(ReplayBuffer(storage=LazyTensorStorage(10)).sampler, ChangePointSampler)


def test_without_replacement_keeps_torchrls_dispatch():
    assert type(RandomSampler(replacement=False)).__name__ == "SamplerWithoutReplacement"


def test_buffer_is_torchrls():
    assert not isinstance(TensorDictReplayBuffer(storage=LazyTensorStorage(10)), ScreenedReplayBuffer)


def test_another_sampler_keeps_torchrls_buffer():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=PrioritizedSampler(10, 0.6, 0.4))
    assert not isinstance(rb, ScreenedReplayBuffer)


def test_a_small_window_still_samples():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
    rb.extend(TensorDict({"x": torch.ones(2)}, [2]))
    assert rb.sample()["x"].eq(1).all()


def test_waits_forever_on_a_refused_screening_sampler():
    import time

    if RandomSampler().__class__.__module__ != "torchrl.data.replay_buffers.samplers":
        if getattr(RandomSampler(), "screening", False):
            time.sleep(600)  # as a test whose worker process died waits on its queue


def test_touches_nothing():
    pass


def test_fails_everywhere():
    raise AssertionError("in the baseline too")
"""


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    tests = tmp_path_factory.mktemp("rb")
    (tests / "test_stand_in.py").write_text(STAND_IN)
    out = tests.parent / "out"
    suite = runpy.run_path(str(BENCH / "torchrl_rb_suite.py"), run_name="bench")
    modes = "random,cps-screening,srb-screening"  # each a pytest session of its own
    args = [str(tests), "--modes", modes, "--out", str(out), "--timeout", "5"]
    return suite["main"](args), out


def _failed(out: Path, mode: str) -> dict[str, str]:
    rows = (line.split("\t") for line in (out / f"{mode}.failed").read_text().splitlines())
    return {node.split("::")[-1]: kind for node, kind, _ in rows}


def test_the_baseline_substitutes_nothing(results):
    summary, out = results
    assert summary["random"]["tests"] == 9
    assert _failed(out, "random") == {"test_fails_everywhere": "baseline"}
    assert summary["random"]["failed_not_in_baseline"] == 0
    # RandomSampler is built by the sampler tests and the buffers' defaults (not Prioritized)
    assert summary["random"]["built"] == 5


def test_the_sampler_substitution_reaches_the_tests_and_the_defaults(results):
    summary, out = results
    assert _failed(out, "cps-screening") == {
        "test_sampler_is_torchrls": "new",
        "test_default_sampler_is_torchrls": "new",
        "test_a_small_window_still_samples": "new",  # min_window defaults to the batch size
        "test_waits_forever_on_a_refused_screening_sampler": "new",  # pytest-timeout's limit
        "test_fails_everywhere": "baseline",
    }
    assert summary["cps-screening"]["failed_not_in_baseline"] == 4
    assert summary["cps-screening"]["built"] == 5  # replacement=False: TorchRL's own dispatch
    assert summary["cps-screening"]["failed_among_built"] == 4


def test_a_hung_test_fails_by_timeout_and_the_suite_goes_on(results):
    _, out = results
    rows = [r.split("\t") for r in (out / "cps-screening.failed").read_text().splitlines()]
    errors = {node.split("::")[-1]: error for node, _, error in rows}
    assert "Timeout" in errors["test_waits_forever_on_a_refused_screening_sampler"]


def test_the_buffer_substitution_keeps_other_samplers_on_torchrls_buffer(results):
    summary, out = results
    failed = _failed(out, "srb-screening")
    assert failed.get("test_buffer_is_torchrls") == "new"
    assert "test_another_sampler_keeps_torchrls_buffer" not in failed
    assert "test_sampler_is_torchrls" not in failed
    assert summary["srb-screening"]["built"] == 2


def test_an_unknown_mode_is_refused_by_name(tmp_path, capsys):
    suite = runpy.run_path(str(BENCH / "torchrl_rb_suite.py"), run_name="bench")
    (tmp_path / "test_x.py").write_text("def test_x():\n    pass\n")
    with pytest.raises(SystemExit):
        suite["main"]([str(tmp_path), "--modes", "random,cpz"])
    assert "--modes: unknown cpz" in capsys.readouterr().err


def test_a_negative_timeout_is_refused_by_name(tmp_path, capsys):
    suite = runpy.run_path(str(BENCH / "torchrl_rb_suite.py"), run_name="bench")
    (tmp_path / "test_x.py").write_text("def test_x():\n    pass\n")
    with pytest.raises(SystemExit):
        suite["main"]([str(tmp_path), "--modes", "random", "--timeout", "-1"])
    assert "--timeout must be >= 0 seconds, got -1" in capsys.readouterr().err


def test_relative_paths_reach_pytest_which_runs_in_the_tests_folder(tmp_path, monkeypatch):
    tests = tmp_path / "rb"
    tests.mkdir()
    (tests / "test_x.py").write_text("def test_x():\n    pass\n")
    (tests / "test_rb_distributed.py").write_text("def test_d():\n    raise AssertionError\n")
    monkeypatch.chdir(tmp_path)
    suite = runpy.run_path(str(BENCH / "torchrl_rb_suite.py"), run_name="bench")
    summary = suite["main"](["rb", "--modes", "random", "--out", "out", "--timeout", "0"])
    assert summary["random"]["tests"] == 1  # the distributed file ignored, as by default
    assert summary["random"]["failed_not_in_baseline"] == 0
    assert (tmp_path / "out" / "random.json").exists()  # the report where --out says
