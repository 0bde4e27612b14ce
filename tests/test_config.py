"""Every field is checked before any work starts: one line naming the field, nothing written."""

from __future__ import annotations

import json

import pytest

from ace_torchrl.experiments import TrainConfig, parse_overrides
from ace_torchrl.experiments.cli import main
from ace_torchrl.experiments.config import ConfigError, schema, schema_difference, validate

# (extra CLI arguments, the field the one-line error must name, a phrase of the message)
BAD = [
    (["gamma=0"], "gamma", "(0, 1]"),
    (["gamma=1.5"], "gamma", "(0, 1]"),
    (["tau=0"], "tau", "(0, 1]"),
    (["tau=2"], "tau", "(0, 1]"),
    (["lr_actor=0"], "lr_actor", "> 0"),
    (["lr_critic=-1e-3"], "lr_critic", "> 0"),
    (["batch_size=0"], "batch_size", ">= 1"),
    (["buffer_size=0"], "buffer_size", ">= 1"),
    (["batch_size=2048", "buffer_size=1000"], "batch_size", "at most buffer_size=1000"),
    (
        ["es_min_window=5000", "buffer_size=5000", "learning_starts=500", "batch_size=64"],
        "es_min_window",
        "None or less than buffer_size=5000 (a window holds at most 4999",
    ),
    (  # a window never holds a whole buffer: screening would skip every update unsaid
        ["--method", "es", "batch_size=5000", "buffer_size=5000", "learning_starts=500"],
        "batch_size",
        "less than buffer_size=5000 for method 'es'",
    ),
    (["noise_sigma_end=2"], "noise_sigma_end", "at most noise_sigma_init=0.9"),
    (["update_every=0"], "update_every", ">= 1"),
    (["updates_per_round=0"], "updates_per_round", ">= 1"),
    (["learning_starts=-1"], "learning_starts", ">= 0"),
    (["max_grad_norm=-0.5"], "max_grad_norm", ">= 0"),
    (["num_cells=0,64"], "num_cells", "ints >= 1"),
    (["noise=brownian"], "noise", "'gaussian' or 'ou'"),
    (["noise_sigma_init=-1"], "noise_sigma_init", ">= 0"),
    (["noise_anneal_fraction=0"], "noise_anneal_fraction", "(0, 1]"),
    (["noise_anneal_fraction=1.5"], "noise_anneal_fraction", "(0, 1]"),
    (["aw_mode=softmax"], "aw_mode", "one of ['paper_signed', 'one_plus', 'robust']"),
    (["aw_mode=paper"], "aw_mode", "renamed or replaced: use 'paper_signed'"),
    (["aw_reward=discounted"], "aw_reward", "one of ['step', 'return_to_go', 'episode_return']"),
    (["reward=dense"], "reward", "one of ['shaped', 'sparse']"),
    (["--episodes", "700", "--num-envs", "500"], "episodes", "not a multiple of num_envs=500"),
    (["eval_every=700"], "eval_every", "not a multiple of num_envs=500"),
    (["aw_m=0"], "aw_m", ">= 1"),
    (
        ["--method", "ma-d", "aw_mode=paper_signed"],
        "aw_mode",
        "method 'ma-d' has no Adaptive Weighting",
    ),
    (
        ["--method", "aw", "es_min_window=64"],
        "es_min_window",
        "method 'aw' has no Experience Screening",
    ),
    (["per_alpha=0.5"], "per_alpha", "method 'ace-d' has no prioritized replay"),
    (["--method", "per", "per_beta=2"], "per_beta", "[0, 1]"),
    (["eval_every=-1"], "eval_every", ">= 0"),
    (["eval_episodes=0"], "eval_episodes", ">= 1"),
    (["--checkpoint-every", "-5"], "checkpoint_every", ">= 0"),
    (["max_steps=0"], "max_steps", ">= 1"),
    (["--episodes", "0"], "episodes", ">= 1"),
    (
        ["--preset", "continuous_1", "--episodes", "2"],
        "episodes",
        "more than the preset's 2 change(s)",
    ),
    (["--num-envs", "0"], "num_envs", ">= 1"),
    (["--seed", "-1"], "seed", "an int from 0 to"),
    (["--seed", str(2**32 - 10_000)], "seed", "must stay under 2**32"),
    (["--device", "tpu"], "device", "'cpu', 'cuda'"),
    (["lr_actr=0.1"], "lr_actr", "did you mean 'lr_actor'?"),
    (["batch_size=ten"], "batch_size", "expected int"),
    (["share_params=maybe"], "share_params", "expected bool"),
    (["compile=fast"], "compile", "expected bool"),
    (['env_options={"bogus": 1}'], "env_options", "['bogus'] are not vmas options"),
    # the run's own arguments: a TypeError ("multiple values") from the env before
    (['env_options={"num_envs": 4}'], "env_options", "['num_envs'] are not vmas options"),
    (['env_options={"vectorized": true}'], "env_options", "['vectorized'] are not vmas"),
    (['env_options={"observe_vel": 1}'], "observe_vel", "must be a bool"),
    (["env_options=[1"], "env_options", "expected dict"),
    (["seed=3"], "seed", "use the --option form"),
    (["tau"], "tau", "must look like key=value"),
    # an empty --run-dir used to fall back to runs/<preset>/<method>/seed<seed> unsaid
    (["--run-dir", ""], "run_dir", "a non-empty path"),
]


@pytest.mark.parametrize("args, field, phrase", BAD, ids=[" ".join(a) for a, _, _ in BAD])
def test_bad_input_is_refused_with_the_field_named(tmp_path, capsys, args, field, phrase):
    run_dir = tmp_path / "run"
    code = main(["train", "--run-dir", str(run_dir), "--no-progress", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert err.startswith("ace-torchrl: error:") and "\n" not in err, err
    assert field in err and phrase in err, err
    assert not run_dir.exists()


@pytest.mark.parametrize(
    "args, words",
    [
        (["--preset", "tag"], "argument --preset: invalid choice: 'tag'"),
        (["--method", "maddpg"], "argument --method: invalid choice: 'maddpg'"),
        (["--backend", "gym"], "argument --backend: invalid choice: 'gym'"),
        (["--logger", "mlflow"], "argument --logger: invalid choice: 'mlflow'"),
        (["--episodes", "many"], "argument --episodes: invalid int value: 'many'"),
    ],
)
def test_bad_choices_name_the_option(capsys, args, words):
    with pytest.raises(SystemExit) as exc:
        main(["train", *args])
    assert exc.value.code == 2 and words in capsys.readouterr().err


def test_at_least_25_refusals_are_tested():
    assert len(BAD) >= 25


def test_overrides_are_typed_and_round_trip():
    values = parse_overrides(
        ["num_cells=128,128", "aw_max_episodes=none", 'env_options={"mpe_faithful": false}']
    )
    assert values == {
        "num_cells": (128, 128),
        "aw_max_episodes": None,
        "env_options": {"mpe_faithful": False},
    }
    cfg = TrainConfig(**values)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown config key 'gama'; did you mean 'gamma'"):
        TrainConfig.from_dict({"gama": 0.9})


@pytest.mark.parametrize("items", [["lr_actor=-1", "lr_actor=0.01"], ["lr-actor=1", "lr_actor=2"]])
def test_an_override_given_twice_is_refused(items):
    """The last value used to win silently, so the first (here an invalid -1) went unchecked."""
    with pytest.raises(ConfigError, match="override 'lr_actor' is given twice"):
        parse_overrides(items)


def test_schema_difference_names_the_fields():
    saved = dict(schema())
    assert schema_difference(saved) == []
    saved["gone"] = "int"
    saved["tau"] = "str"
    del saved["gamma"]
    diff = schema_difference(saved)
    assert "field 'gamma' is new in this version" in diff
    assert "field 'gone' no longer exists" in diff
    assert any("'tau' changed type" in d for d in diff)


def test_prioritized_replay_without_torchrls_extension_is_refused_before_the_run(
    tmp_path, capsys, monkeypatch
):
    """torchrl 0.11-0.13 with torch 2.13-2.14 load no C++ extension: ``--method per`` would
    die in ``PrioritizedSampler`` after writing ``config.json``."""
    from ace_torchrl import compat

    monkeypatch.setattr(compat, "HAS_TORCHRL_EXTENSION", False)
    run_dir = tmp_path / "run"
    code = main(["train", "--method", "per", "--run-dir", str(run_dir), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "method='per' uses prioritized replay" in err, err
    assert "C++ extension" in err and not run_dir.exists()


def test_check_here_names_the_device_as_the_env_factory_does(monkeypatch):
    """One device check for a run's start and the env factory: a missing CUDA or a CUDA index
    beyond the machine is a ``ConfigError`` naming the device, before anything is written."""
    import torch

    from ace_torchrl.experiments.config import check_here

    check_here(TrainConfig(device="cpu"))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError, match="device='cuda:0' was asked for but CUDA is not"):
        check_here(TrainConfig(device="cuda:0"))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    check_here(TrainConfig(device="cuda:1"))
    with pytest.raises(ConfigError, match="device='cuda:2' was asked for but this machine has 2"):
        check_here(TrainConfig(device="cuda:2"))


def test_run_dir_takes_a_path_and_config_json_holds_its_string(tmp_path):
    cfg = TrainConfig(run_dir=tmp_path / "run")
    validate(cfg)
    assert json.loads(cfg.to_json())["run_dir"] == str(tmp_path / "run")
    for bad in ("", b"run", 3):
        with pytest.raises(ConfigError, match=r"run_dir=.* a non-empty path"):
            validate(TrainConfig(run_dir=bad))
