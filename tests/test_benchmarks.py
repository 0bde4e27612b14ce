"""The benchmark scripts' new fields: present, positive, computed from their own parts.

Not timing tests: tiny sizes, one round; they check that the scripts keep working and that
each derived figure is what its parts say.
"""

from __future__ import annotations

import json
import runpy
import statistics
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(script: str, args: list[str], capsys) -> dict:
    bench = runpy.run_path(str(BENCH / script), run_name="bench")
    bench["main"](["--json", *args])
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _assert_rounded_ratio(result: dict, ratio: str, num: str, den: str) -> None:
    """``result[ratio]`` is ``result[num] / result[den]``, all three rounded to 2 decimals:
    the reported ratio lies within what the rounding of its parts allows, and no further."""
    half = 0.005
    low = (result[num] - half) / (result[den] + half) - half
    high = (result[num] + half) / max(result[den] - half, 1e-9) + half
    assert low <= result[ratio] <= high, (ratio, result[ratio], result[num], result[den])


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


def test_env_benchmark_times_the_vectorized_mpe2_step_against_world_by_world(capsys):
    out = _run(
        "bench_envs.py",
        [
            *("--vmas-envs", "8", "--mpe-envs", "2", "--mpe-run-envs", "4"),
            *("--steps", "25", "--rounds", "1", "--mpe-run-rounds", "1", "--threads", "1"),
        ],
        capsys,
    )
    assert out["mpe_run_num_envs"] == 4
    vec, ref = out["mpe_run_vectorized_steps_per_s"], out["mpe_run_world_by_world_steps_per_s"]
    assert vec > 0 and ref > 0
    assert out["mpe_run_vectorized_speedup"] == pytest.approx(vec / ref, rel=0.02, abs=0.06)


def test_inductor_relu_benchmark_times_both_patterns(capsys):
    result = _run("inductor_relu.py", ["--shape", "2", "8", "64", "--calls", "3"], capsys)
    for key in ("eager_relu_ms", "compiled_relu_ms", "eager_relu_and_mask_ms"):
        assert result[key] > 0, key
    assert result["mask_store_over_relu"] == pytest.approx(
        result["compiled_relu_and_mask_ms"] / result["eager_relu_ms"], rel=0.1, abs=0.1
    )


def test_threads_benchmark_times_the_update_on_every_core_on_one_and_side_by_side(capsys):
    args = ["--num-envs", "8", "--capacity", "3000", "--batch", "64", "--updates", "2"]
    result = _run("bench_threads.py", [*args, "--rounds", "1"], capsys)
    assert result["threads"] == 2 and result["rounds"] == 1
    for key in ("update", "one_thread_update", "side_by_side_update", "sample"):
        assert result[f"{key}_ms"] > 0, key
    # one round: each ratio is its round's, whose floor is the reported one
    for key in ("update", "one_thread_update", "side_by_side_update"):
        _assert_rounded_ratio(result, f"{key}_over_floor", f"{key}_ms", "flop_floor_update_ms")
    _assert_rounded_ratio(result, "side_by_side_speedup", "update_ms", "side_by_side_update_ms")
    _assert_rounded_ratio(result, "sample_share", "sample_ms", "update_ms")


def test_threads_benchmark_reports_a_dead_worker_and_refuses_bad_input(capsys):
    bench = runpy.run_path(str(BENCH / "bench_threads.py"), run_name="bench")
    side = bench["SideBySide"](1, num_envs=0, capacity=100, updates=1, batch=8)
    with pytest.raises(RuntimeError, match=r"(?s)a worker died.*--num-envs must be at least 1"):
        side.wait_ready()  # it refused num_envs=0 and exited: its error, not a hang
    side.close()
    for argv, message in [
        (["--rounds", "0"], "--rounds must be at least 1, got 0"),
        (["--capacity", "8", "--batch", "64"], "--capacity must be at least --batch (64), got 8"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            bench["main"](argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_train_benchmark_reports_a_real_run_and_its_floor(capsys):
    result = _run(
        "bench_train.py",
        [
            *("--num-envs", "20", "--steps", "1000", "--buffer", "5000", "--batch", "64"),
            *("--rounds", "3", "--loop-rounds", "2"),
            "--no-cold-compile",  # an empty inductor cache compiles for 20-75 s: the slow test
            "--paper-args",
            # the default 2x64 networks and batch 64, as the update timing above: the compiled
            # run then finds its graph in inductor's on-disk cache instead of compiling again
            "--episodes 60 --num-envs 10 batch_size=64 buffer_size=5000 learning_starts=300"
            " eval_episodes=8 eval_every=20",
        ],
        capsys,
    )
    for key in (  # the whole-loop and update figures the README quotes
        "ours_env_steps_per_s",
        "reference_env_steps_per_s",
        "speedup",
        "ours_update_ms",
        "reference_update_ms",
        "update_speedup",
        "flop_floor_update_ms",
        "num_envs",
        "update_every",
        "batch",
        "paper_scale_projected_s",
        "peak_rss_mb",
    ):
        assert result[key] > 0, key
    assert result["loop_rounds"] == 2  # the whole loops ran in two pairs
    # the projection's update count follows the runner's own rule: the rule gives the counts
    # the real runs made (the paper-scale one's, at 10 worlds from 300 transitions on, and the
    # loop's), and 7,250 (not 7,500) for a paper-scale run at the defaults
    bench = runpy.run_path(str(BENCH / "bench_train.py"), run_name="bench")
    count = bench["scheduled_updates"]
    run = {"learning_starts": 300, "batch_size": 64, "buffer_size": 5000}
    assert result["paper_scale_updates"] == count(60 * 25, 10 * 25, **run) > 0
    loop = {"learning_starts": 5000, "batch_size": 64, "buffer_size": 5000}
    assert result["ours_updates"] == count(result["loop_env_steps"], 20 * 25, **loop)
    assert result["paper_scale_projected_updates"] == count(750_000, 20 * 25, **loop) > 0
    paper = {"learning_starts": 25_600, "batch_size": 1024, "buffer_size": 1_000_000}
    assert count(750_000, 500 * 25, **paper) == 7_250
    assert result["paper_scale_episodes"] == 60
    assert result["paper_scale_env_steps"] == 60 * 25
    assert result["paper_scale_updates"] > 0
    assert result["paper_scale_peak_rss_mb"] > 100
    assert result["paper_scale_measured_s"] >= result["paper_scale_train_s"] > 0
    # the run's floor, at its own settings (its 10 worlds and 8 evaluation worlds, not the
    # benchmark's --num-envs 20) and the rates measured around the run (not the update
    # rounds' rate)
    floors = runpy.run_path(str(BENCH / "floors.py"))
    assert result["paper_scale_batch"] == 64
    assert (result["paper_scale_num_envs"], result["paper_scale_eval_episodes"]) == (10, 8)
    floor = (
        result["paper_scale_updates"]
        * floors["update_flops"](result["paper_scale_batch"])
        / (result["paper_scale_matmul_gflops"] * 1e9)
        + result["paper_scale_env_steps"] / result["vmas_raw_env_steps_per_s"]
        + result["paper_scale_eval_env_steps"] / result["vmas_raw_eval_env_steps_per_s"]
    )
    # 3 curve points (every 20 of 60 episodes) and 4 cross-play pairings, 8 worlds x 25 steps
    assert result["paper_scale_eval_env_steps"] == (3 + 4) * 8 * 25
    assert result["paper_scale_floor_s"] == pytest.approx(floor, rel=0.05, abs=0.05)
    assert result["floor_ratio"] == pytest.approx(
        result["paper_scale_measured_s"] / result["paper_scale_floor_s"], rel=0.05
    )
    # compile=True: the update timed in the same rounds, and the same run compiled
    assert result["ours_compiled_update_ms"] > 0 and result["compile_s"] > 0
    assert "compile_cold_s" not in result  # --no-cold-compile
    assert result["matmul_gflops"] > 0
    assert result["flop_floor_update_ms"] == pytest.approx(
        result["update_gflop"] / result["matmul_gflops"] * 1e3, rel=0.02, abs=0.02
    )
    _assert_rounded_ratio(
        result, "compiled_update_over_floor", "ours_compiled_update_ms", "flop_floor_update_ms"
    )
    assert result["paper_scale_compiled_updates"] == result["paper_scale_updates"]
    compiled_floor = (
        result["paper_scale_compiled_updates"]
        * floors["update_flops"](result["paper_scale_batch"])
        / (result["paper_scale_compiled_matmul_gflops"] * 1e9)
        + result["paper_scale_env_steps"] / result["paper_scale_compiled_vmas_raw_env_steps_per_s"]
        + result["paper_scale_eval_env_steps"]
        / result["paper_scale_compiled_vmas_raw_eval_env_steps_per_s"]
    )
    assert result["paper_scale_compiled_floor_s"] == pytest.approx(compiled_floor, rel=0.05)
    assert result["compiled_floor_ratio"] == pytest.approx(
        result["paper_scale_compiled_measured_s"] / result["paper_scale_compiled_floor_s"],
        rel=0.05,
    )
    _assert_rounded_ratio(result, "update_over_floor", "ours_update_ms", "flop_floor_update_ms")
    # the same ratios round by round, recomputed from the rounds' own figures: each round's
    # contender over the floor at the mean of the rates measured right before and after it,
    # and the reference over ours in the same round. Comparing the paired ratios with the
    # whole ones instead would test the machine: under `make test` two suites share the 2
    # cores, and with three rounds the two disagreed 8.5x (update_speedup 0.25, paired 2.13)
    rounds = result["update_rounds"]
    assert result["rounds"] == 3
    names = {"ours", "reference", "matmuls", "kernels", "compiled"}
    assert set(rounds) == names and all(
        len(r["ms"]) == len(r["gflops"]) == 3 for r in rounds.values()
    )
    assert statistics.median(rounds["ours"]["ms"]) == pytest.approx(
        result["ours_update_ms"], abs=0.01
    )

    def over_floor(name: str) -> float:
        r = rounds[name]
        floors = [result["update_gflop"] / ((b + a) / 2) * 1e3 for b, a in r["gflops"]]
        return statistics.median(ms / f for ms, f in zip(r["ms"], floors, strict=True))

    for paired, expected in (
        ("paired_update_over_floor", over_floor("ours")),
        ("paired_compiled_update_over_floor", over_floor("compiled")),
        ("paired_kernels_over_floor", over_floor("kernels")),
        (
            "paired_update_speedup",
            statistics.median(
                r / o for r, o in zip(rounds["reference"]["ms"], rounds["ours"]["ms"], strict=True)
            ),
        ),
    ):
        assert result[paired] > 0
        assert result[paired] == pytest.approx(expected, rel=0.02, abs=0.01), paired
    _assert_rounded_ratio(result, "update_speedup", "reference_update_ms", "ours_update_ms")
    # the update's products alone, timed; whether they take fewer ms than the whole update is
    # a timing claim (docs/performance.md, an idle machine), not one a contended CI can test
    assert result["update_matmuls_ms"] > 0
    assert result["update_matmuls"] >= 20
    # their FLOPs, counted from their shapes, are within the 4A + 6C model's (an upper bound)
    assert 0 < result["update_matmuls_gflop"] <= result["update_gflop"]
    assert result["own_floor_update_ms"] == pytest.approx(
        result["flop_floor_update_ms"] * result["update_matmuls_gflop"] / result["update_gflop"],
        rel=0.05,
        abs=0.02,
    )
    _assert_rounded_ratio(result, "update_over_own_floor", "ours_update_ms", "own_floor_update_ms")
    assert result["update_over_own_floor"] >= result["update_over_floor"]
    _assert_rounded_ratio(result, "matmuls_over_floor", "update_matmuls_ms", "flop_floor_update_ms")
    # every operator of the update (and its share of a sampling call), replayed alone
    assert result["update_kernels_ms"] > 0
    assert result["update_kernel_ops"] > 4 * result["update_matmuls"]
    _assert_rounded_ratio(result, "kernels_over_floor", "update_kernels_ms", "flop_floor_update_ms")


def test_kernel_replay_runs_the_recorded_operators_on_their_operands_and_resets_writes():
    kernels = runpy.run_path(str(BENCH / "update_kernels.py"))
    torch.manual_seed(0)
    linear = torch.nn.Linear(5, 3)
    opt = torch.optim.SGD(linear.parameters(), lr=0.5)
    x = torch.randn(4, 5).expand(2, 4, 5)  # an expanded (overlapping) operand is copied as is

    def step():
        opt.zero_grad()
        torch.relu_(linear(x)).sum().backward()
        opt.step()

    calls = kernels["record_kernels"](step)
    names = [func.__name__ for func, _, _ in calls]
    # forward, backward and the optimiser's in-place update, in order
    assert names.index("relu_.default") < names.index("threshold_backward.default")
    assert any(n.startswith("_foreach_add_") or n == "add_.Tensor" for n in names)
    operands = [a for _, args, _ in calls for a in args if isinstance(a, torch.Tensor)]
    assert any(0 in a.stride() for a in operands)  # the expanded input kept its layout
    # an operand an earlier operator produced is that operator's output, not a copy
    relu_input = next(args[0] for f, args, _ in calls if f.__name__ == "relu_.default")
    assert isinstance(relu_input, kernels["_Ref"])
    assert relu_input.call < names.index("relu_.default")  # the bias add before it
    assert names[relu_input.call] == "add.Tensor"
    replay = kernels["Replay"](calls)
    recorded = kernels["record_kernels"](replay)
    assert [func for func, _, _ in recorded] == [func for func, _, _ in calls]
    # the replay writes into its own copies, never into the model's tensors
    weight = linear.weight.detach().clone()
    replay()
    assert torch.equal(linear.weight, weight)
    # the copies it wrote into drift with each replay; reset puts them back
    written = [t for t in replay._pristine]
    assert written and any(not torch.equal(t, p) for t, p in written)
    replay.reset()
    assert all(torch.equal(t, p) for t, p in written)


@pytest.mark.parametrize("flag", ["--rounds", "--loop-rounds"])
def test_train_benchmark_refuses_zero_rounds_before_any_work(flag, capsys):
    bench = runpy.run_path(str(BENCH / "bench_train.py"), run_name="bench")
    with pytest.raises(SystemExit) as exit_info:
        bench["main"]([flag, "0"])
    assert exit_info.value.code == 2
    assert f"{flag} must be at least 1, got 0" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("paper_args", "message"),
    [
        ("num_cells=32,32", "--paper-args sets num_cells=(32, 32); the floor prices only"),
        ("--backend mpe", "--paper-args sets backend='mpe'"),
        ("batch_size=0", "--paper-args: batch_size=0"),
        ("""env_options='{"num_hunters": 5}'""", "--paper-args sets env_options="),
        ("--device cuda", "--paper-args sets device='cuda'"),
        ("--run-dir /tmp/x", "--paper-args sets --run-dir; use --paper-run-dir"),
    ],
)
def test_train_benchmark_refuses_paper_args_its_floor_cannot_price(paper_args, message):
    bench = runpy.run_path(str(BENCH / "bench_train.py"), run_name="bench")
    with pytest.raises(SystemExit, match=message.replace("(", r"\(").replace(")", r"\)")):
        bench["main"](["--paper-args", paper_args, "--rounds", "1"])


def test_paper_scale_config_is_the_run_the_cli_would_train():
    fresh = runpy.run_path(str(BENCH / "fresh_runs.py"))
    config = fresh["paper_scale_config"](["--num-envs", "10", "batch_size=64", "eval_episodes=8"])
    assert (config.num_envs, config.batch_size, config.eval_episodes) == (10, 64, 8)
    assert (config.preset, config.method, config.seed) == ("ablation", "ma-d", 0)
    default = fresh["paper_scale_config"]([])
    assert (default.num_envs, default.batch_size, default.eval_episodes) == (500, 1024, 500)


def test_matmul_recorder_sees_forward_and_backward_and_replays_the_same_layouts():
    update_matmuls = runpy.run_path(str(BENCH / "update_matmuls.py"))
    linear = torch.nn.Linear(5, 3)
    x = torch.randn(4, 5, requires_grad=True)
    calls = update_matmuls["record_matmuls"](lambda: linear(x).sum().backward())
    # forward addmm; backward: the input's gradient and the weight's gradient
    names = [func.__name__ for func, _, _ in calls]
    assert names[0] == "addmm.default" and names[1:].count("mm.default") == 2
    seen = [[a[:2] for a in spec if isinstance(a, tuple)] for _, spec, _ in calls]
    recorded = update_matmuls["record_matmuls"](update_matmuls["replay"](calls))
    assert [[a[:2] for a in spec if isinstance(a, tuple)] for _, spec, _ in recorded] == seen
    # 2 m k n each: forward (4x5 @ 5x3), input gradient (4x3 @ 3x5), weight gradient (3x4 @ 4x5)
    assert update_matmuls["flops"](calls) == 3 * 2 * 4 * 5 * 3
    batched = update_matmuls["record_matmuls"](
        lambda: torch.baddbmm(torch.zeros(2, 4, 3), torch.randn(2, 4, 5), torch.randn(2, 5, 3))
    )
    assert update_matmuls["flops"](batched) == 2 * (2 * 4 * 5 * 3)


def _learning_tree(root, level: float, tr: float):
    from test_report import curve, write_run

    for seed in range(3):
        ev = {p: {"hunters": 5.0, "prey": 1.0} for p in ("TT", "RR")}
        ev["TR"] = {"hunters": tr + seed, "prey": 0.0}
        ev["RT"] = {"hunters": 3.0, "prey": 1.0 + 0.1 * seed}
        write_run(root, "ma-d", seed, curve(level, 3000.0, seed), final_eval=ev)
    return root


def test_learning_check_passes_the_same_outcome_and_fails_a_shifted_one(tmp_path, capsys):
    from ace_torchrl.experiments.report import build_report, write_report

    reference = _learning_tree(tmp_path / "old" / "ablation", 22.0, 30.0)
    summary = write_report(build_report(reference), tmp_path / "report") / "summary.json"
    check = runpy.run_path(str(BENCH / "learning_check.py"), run_name="bench")["main"]
    same = check([str(reference), "--reference", str(summary), "--json"])
    assert same["all_within"] and set(same["figures"]) == {
        "hunters_final_level",
        "prey_final_level",
        "TR",
        "RT",
    }
    # the hunters learn less (level 18 instead of 22) and are worse against random prey
    shifted = _learning_tree(tmp_path / "new" / "ablation", 18.0, 20.0)
    worse = check([str(shifted), "--reference", str(summary), "--json"])
    assert not worse["all_within"]
    assert not worse["figures"]["hunters_final_level"]["within"]
    assert not worse["figures"]["TR"]["within"] and worse["figures"]["RT"]["within"]
    capsys.readouterr()


def test_learning_check_refuses_another_preset_or_a_missing_method(tmp_path, capsys):
    from ace_torchrl.experiments.report import build_report, write_report

    runs = _learning_tree(tmp_path / "runs" / "ablation", 22.0, 30.0)
    summary = write_report(build_report(runs), tmp_path / "report") / "summary.json"
    check = runpy.run_path(str(BENCH / "learning_check.py"), run_name="bench")["main"]
    with pytest.raises(SystemExit, match="no 'es' runs"):
        check([str(runs), "--reference", str(summary), "--method", "es", "--json"])
    other = json.loads(summary.read_text())
    other["preset"] = "obstacles"
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit, match="preset 'ablation', the reference 'obstacles'"):
        check([str(runs), "--reference", str(tmp_path / "other.json"), "--json"])
    capsys.readouterr()


def _seed_tree(root, level: float, tr: float, seeds=range(5)):
    from test_report import curve, write_run

    for seed in seeds:
        ev = {p: {"hunters": 5.0, "prey": 1.0} for p in ("TT", "RR")}
        ev["TR"] = {"hunters": tr + seed, "prey": 0.0}
        ev["RT"] = {"hunters": 3.0 + 0.1 * seed, "prey": 1.0}
        write_run(root, "ma-d", seed, curve(level, 3000.0, seed), final_eval=ev)
    return root


def test_learning_check_two_sample_pools_reference_trees_and_detects_a_shift(tmp_path, capsys):
    check = runpy.run_path(str(BENCH / "learning_check.py"), run_name="bench")["main"]
    # the reference at two floating-point orders: one tree each, pooled
    refs = [
        str(_seed_tree(tmp_path / f"ref{i}" / "ablation", 22.0, tr))
        for i, tr in ((1, 30.0), (2, 30.5))
    ]
    same = _seed_tree(tmp_path / "same" / "ablation", 22.0, 30.0)
    result = check([str(same), "--reference-runs", *refs, "--json"])
    assert result["no_difference_detected"] and not result["missing"]
    assert result["duplicates"] == []
    for name, row in result["figures"].items():
        assert (row["n"], row["reference_n"]) == (5, 10), name
        assert row["p_holm"] >= row["p"] and not row["different"], name
        assert row["difference_low"] <= row["difference"] <= row["difference_high"], name
    # the hunters learn less (their level 12 instead of 22; the prey's return mirrors it)
    # and score less against random prey; the prey against random hunters are unchanged
    shifted = _seed_tree(tmp_path / "new" / "ablation", 12.0, 15.0)
    worse = check([str(shifted), "--reference-runs", *refs, "--json"])
    assert not worse["no_difference_detected"]
    rows = worse["figures"]
    assert rows["hunters_final_level"]["different"] and rows["TR"]["different"]
    assert rows["prey_final_level"]["different"] and not rows["RT"]["different"]
    assert rows["TR"]["difference"] == pytest.approx(-15.25)
    assert rows["TR"]["difference_high"] < 0
    with pytest.raises(SystemExit, match="no 'es' runs"):
        check([str(same), "--reference-runs", *refs, "--method", "es", "--json"])
    # one tree given twice (or a thread count that changed nothing): its seeds count once
    twice = check([str(same), "--reference-runs", refs[0], refs[0], "--json"])
    assert {row["reference_n"] for row in twice["figures"].values()} == {5}
    assert twice["duplicates"] == [{"source": refs[0], "seed": s} for s in range(5)]
    # the pooled reference saved, then used in place of its trees: the same verdicts
    saved = tmp_path / "reference.json"
    check([str(shifted), "--reference-runs", *refs, "--save-reference", str(saved), "--json"])
    sources = json.loads(saved.read_text())["sources"]
    assert [(s["runs"], s["seeds"], s["platforms"]) for s in sources] == [
        (ref, [0, 1, 2, 3, 4], [None]) for ref in refs
    ]
    again = check([str(shifted), "--reference-runs", str(saved), "--json"])
    assert again["figures"] == worse["figures"]
    with pytest.raises(SystemExit, match="holds 'ma-d' seeds, not 'es'"):
        check([str(same), "--reference-runs", str(saved), "--method", "es", "--json"])
    other = tmp_path / "other.json"
    other.write_text(json.dumps(json.loads(saved.read_text()) | {"preset": "obstacles"}))
    with pytest.raises(SystemExit, match=r"preset 'ablation', the reference .*'obstacles'"):
        check([str(same), "--reference-runs", str(other), "--json"])
    capsys.readouterr()


def test_learning_check_holm_adjusts_step_down():
    holm = runpy.run_path(str(BENCH / "learning_check.py"), run_name="bench")["holm"]
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])


def test_learning_check_detectable_shift_is_what_its_verdict_detects_80_percent_of_the_time():
    import numpy as np

    check = runpy.run_path(str(BENCH / "learning_check.py"), run_name="bench")
    multiplier = check["detectable_multiplier"](5, 5)
    assert 4.0 < multiplier < 6.0
    assert check["detectable_multiplier"](3, 3) is None  # p >= 0.1 with 3 seeds a side
    rng = np.random.default_rng(7)
    se = np.sqrt(1 / 5 + 1 / 5)

    def detected(k: float, draws: int = 100) -> float:  # TR shifted, the other figures not
        hits = 0
        for _ in range(draws):
            ours = {name: list(rng.standard_normal(5)) for name in check["FIGURES"]}
            reference = {name: list(rng.standard_normal(5)) for name in check["FIGURES"]}
            ours["TR"] = [v + k * se for v in ours["TR"]]
            hits += check["two_sample"](ours, reference)["figures"]["TR"]["different"]
        return hits / draws

    assert 0.68 <= detected(multiplier) <= 0.92  # 80%, within its sampling error
    assert detected(2.8) <= 0.45  # the old normal-theory figure: about a quarter


def test_learning_check_refuses_save_reference_without_reference_runs(tmp_path, capsys):
    check = runpy.run_path(str(BENCH / "learning_check.py"), run_name="bench")["main"]
    with pytest.raises(SystemExit) as exit_info:
        check([str(tmp_path), "--save-reference", str(tmp_path / "ref.json")])
    assert exit_info.value.code == 2
    assert "--save-reference needs --reference-runs" in capsys.readouterr().err
    assert not (tmp_path / "ref.json").exists()


def test_learning_check_holm_array_is_holm_per_column():
    import numpy as np

    check = runpy.run_path(str(BENCH / "learning_check.py"), run_name="bench")
    p = np.random.default_rng(3).uniform(size=(4, 50)) ** 3
    by_column = np.array([check["holm"](list(column)) for column in p.T]).T
    assert np.allclose(check["holm_array"](p), by_column)


def test_learning_check_interval_mode_rejects_unchanged_outcomes_far_above_5_percent(capsys):
    result = _run("learning_check_null.py", ["--sims", "300", "--resamples", "2000"], capsys)
    # the new mean's own sampling error: about 28% at 5 seeds a side, not 5%
    assert 0.15 < result["outside_rate"] < 0.45
    assert result["any_of_four"] == pytest.approx(1 - (1 - result["outside_rate"]) ** 4, abs=1e-3)
    with pytest.raises(SystemExit, match="--n must be >= 2"):
        _run("learning_check_null.py", ["--n", "1"], capsys)


@pytest.mark.slow
def test_a_cold_compile_is_timed_in_a_fresh_process_with_an_empty_cache(tmp_path):
    bench = runpy.run_path(str(BENCH / "bench_train.py"), run_name="bench")
    cache = tmp_path / "inductor"
    cold = bench["cold_compile_s"](10, 64, 1, str(cache))
    assert any(cache.iterdir())  # it compiled into the empty cache ...
    warm = bench["cold_compile_s"](10, 64, 1, str(cache))
    assert warm < cold  # ... and a second process finds its graph there


def test_aw_switch_off_replay_reproduces_the_committed_records(capsys):
    """The committed continuous_2 records were made with today's AW switch-off rule (rerun
    on 2026-12-24): replaying it gives their logged switch-offs exactly, the rule from before
    2026-12-24 gives others on each of them, and a switch-off in a change's own batch (which
    the record cannot show) is left out of the comparison."""
    runs = sorted((BENCH.parent / "reports" / "continuous_2" / "runs").glob("a*/seed*"))
    assert {r.parent.name for r in runs} == {"aw", "ace-d"} and len(runs) == 10
    bench = runpy.run_path(str(BENCH / "aw_switch_off.py"), run_name="bench")
    bench["main"](["--json", *map(str, runs)])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["n"] == 10 and result["made_with_current_rule"] == 10
    assert all(r["replay_matches"] == ["current"] for r in result["runs"])
    assert all(r["logged"] for r in result["runs"])  # AW switched off in every one
    assert result["same_run"] == 0  # the old rule would have switched off elsewhere
    at_a_change = [r for r in result["runs"] if set(r["current"]) & set(r["changes"])]
    assert at_a_change and all(  # replayed at the change's batch, not in the record
        not set(r["logged"]) & set(r["changes"]) for r in at_a_change
    )


def test_bootstrap_coverage_measures_the_percentile_intervals_shortfall(capsys):
    result = _run("bootstrap_coverage.py", ["--trials", "200", "--n", "5", "20"], capsys)
    normal = result["coverage"]["normal"]
    # at 5 seeds the reports' percentile interval holds the mean far less than 95% of the
    # time, Student's t about 95%; with 20 seeds the gap closes
    assert normal["5"]["percentile"] < 0.9 < normal["5"]["t"]
    assert (
        normal["5"]["t"] - normal["5"]["percentile"]
        > normal["20"]["t"] - normal["20"]["percentile"]
    )
    claims = {(c["report"], c["change"], c["claim"]): c for c in result["decided_claims"]}
    trapped = claims["obstacles", 1, "trapped"]  # judged again on the committed records
    assert trapped["verdict"] == "contradicted" and trapped["t_verdict"] == "cannot be judged"
    low, high = trapped["t"]
    assert low < trapped["percentile"][0] and high > trapped["percentile"][1]  # wider
    assert claims["compound", 1, "speed"]["stands"]
    for bad in (["--n", "1"], ["--trials", "0"]):
        with pytest.raises(SystemExit):
            _run("bootstrap_coverage.py", bad, capsys)
    assert "--trials must be at least 1, got 0" in capsys.readouterr().err
