"""Reports on tiny synthetic run trees: paired statistics, censoring, verdicts, the premise,
figures, the protocol check, exclusions."""

from __future__ import annotations

import copy
import csv
import json

import numpy as np
import pytest

from ace_torchrl.experiments import ConfigError
from ace_torchrl.experiments.cli import main
from ace_torchrl.experiments.report import PAPER, build_report, write_report
from ace_torchrl.experiments.report.markdown import markdown
from ace_torchrl.metrics import steady_state

EP = np.arange(500, 30_001, 500)
CHANGE = 10_000


PROTOCOL = {"reward": "shaped", "eval_every": 500, "eval_episodes": 500, "episodes": 30_000}


def curve(level: float, tau: float, seed: int, before: float = 10.0) -> np.ndarray:
    """Flat at ``before`` until the change, then settles to ``level`` with time constant
    ``tau``; the seed shifts the whole run (a paired effect) and adds a little noise."""
    rng = np.random.default_rng(seed)
    y = np.where(
        EP <= CHANGE, before, level - (level - before) * np.exp(-np.maximum(EP - CHANGE, 0) / tau)
    )
    return y + seed + 0.05 * rng.standard_normal(len(EP))


def write_run(root, label, seed, hunters, *, summary=True, final_eval=None, config=None, aw=False):
    d = root / label / f"seed{seed}"
    d.mkdir(parents=True)
    method = label.split("-paper")[0].split("+")[0]
    cfg = {"preset": "ablation", "method": method, "backend": "vmas", "seed": seed, **PROTOCOL}
    (d / "config.json").write_text(json.dumps({**cfg, **(config or {})}))
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        cols = [
            "episodes",
            "phase",
            "hunters_return",
            "prey_return",
            "eval_TT_hunters",
            "eval_TT_prey",
        ]
        if aw:
            cols += [
                f"aw_weight_{q}_{t}" for t in ("hunters", "prey") for q in ("q05", "q50", "q95")
            ]
        w.writerow(cols)
        for e, h in zip(EP, hunters, strict=True):
            row = [int(e), int(e > CHANGE), h + 3.0, -h / 2, h, -h / 2]
            w.writerow(row + ([0.5, 1.0, 1.5] * 2 if aw else []))
    if summary:
        (d / "summary.json").write_text(
            json.dumps(
                {
                    "episodes": 30_000,
                    "changes": [{"phase": 1, "episode": CHANGE}],
                    **({"final_eval": final_eval} if final_eval else {}),
                }
            )
        )
    return d


# method: (final level, settling time) -- ma-d lower and slow, ace-d higher and fast
TREE = {"ma-s": (30.0, 3000.0), "ma-d": (22.0, 3000.0), "ace-d": (29.0, 1000.0)}


def write_tree(root):
    for label, (level, tau) in TREE.items():
        for seed in range(4):
            write_run(root, label, seed, curve(level, tau, seed), aw=label == "ace-d")
    return root


@pytest.fixture
def tree(tmp_path):
    """A fresh copy of the tree, for the tests that add runs to it."""
    return write_tree(tmp_path / "ablation")


@pytest.fixture(scope="module")
def tree_report(tmp_path_factory):
    """``build_report`` of the tree, built once for the tests that only read it."""
    root = write_tree(tmp_path_factory.mktemp("shared") / "ablation")
    return build_report(root)


def test_per_run_metrics_are_the_metrics_on_the_evaluation_curve(tree_report):
    report = tree_report
    seg = report["per_run"]["ace-d"][0]["segments"][1]["hunters"]
    direct = steady_state(EP, curve(29.0, 1000.0, 0), change=CHANGE, end=30_000)
    assert seg["k"] == direct.k and seg["final_level"] == pytest.approx(direct.final_level)
    train = report["per_run"]["ace-d"][0]["segments"][1]["train_hunters"]
    assert train["final_level"] == pytest.approx(
        direct.final_level + 3.0, abs=0.1
    )  # labelled apart


def test_comparisons_are_paired_over_seeds(tree_report):
    row = tree_report["tables"][0]["teams"]["hunters"]["ace-d"]
    diff = row["vs_ma-d"]["final_level_diff"]
    # the seed offset cancels in the pairs: 29 - 22 = 7 exactly, a tight interval
    assert diff["mean"] == pytest.approx(7.0, abs=0.05) and diff["n"] == 4
    assert diff["high"] - diff["low"] < 0.2
    assert row["final_level"]["high"] - row["final_level"]["low"] > 1.0  # unpaired: wide
    assert row["vs_ma-d"]["prob_of_improvement"]["p"] == 1.0
    assert row["final_level_iqm"]["iqm"] == pytest.approx(29 + 1.5, abs=0.1)
    assert row["k_km"]["censored"] == 0 and row["k_km"]["median"] is not None


def test_claims_get_verdicts_from_the_paired_intervals(tree_report):
    claims = {c["key"]: c for c in tree_report["claims"]}
    assert claims["trapped"]["verdict"] == "supported"  # (22 - 30) / 30 = -0.27
    assert claims["reward"]["verdict"] == "supported"  # (29 - 22) / 22 = 0.32
    assert claims["speed"]["verdict"] == "supported"  # tau 1000 vs 3000
    assert claims["reward"]["stat"]["mean"] == pytest.approx((29 - 22) / (22 + 1.5), abs=0.01)


def test_claims_that_fail_are_contradicted(tmp_path):
    root = tmp_path / "ablation"
    for label, level in (("ma-s", 30.0), ("ma-d", 29.0), ("ace-d", 28.0)):
        for seed in range(4):
            write_run(root, label, seed, curve(level, 2000.0, seed))
    claims = {c["key"]: c["verdict"] for c in build_report(root)["claims"]}
    assert claims["trapped"] == "contradicted" and claims["reward"] == "contradicted"


def test_an_unsettled_seed_is_censored_not_dropped(tmp_path):
    root = tmp_path / "ablation"
    for seed in range(4):
        write_run(root, "ma-s", seed, curve(30.0, 1000.0, seed))
        y = curve(30.0, 1000.0, seed)
        if seed == 3:
            y = np.where(EP > CHANGE, np.linspace(10, 60, len(EP)), y)  # never settles
        write_run(root, "ace-d", seed, y)
    row = build_report(root)["tables"][0]["teams"]["hunters"]["ace-d"]
    assert row["n"] == 4 and row["settled"] == "3/4" and row["final_level"]["n"] == 4
    assert row["k_km"]["censored"] == 1 and row["k_km"]["n"] == 4
    assert row["R_settled"]["n"] == 3


def test_one_seed_cannot_be_judged(tmp_path):
    root = tmp_path / "ablation"
    for label in TREE:
        write_run(root, label, 0, curve(TREE[label][0], 2000.0, 0))
    claims = build_report(root)["claims"]
    assert {c["verdict"] for c in claims} == {"cannot be judged"}
    assert "1 paired seed(s)" in claims[0]["reason"]


def test_three_seeds_cannot_be_judged_even_all_on_one_side(tmp_path):
    """With 3 paired seeds the percentile interval is their range: no verdict."""
    root = tmp_path / "ablation"
    for label in TREE:
        for seed in range(3):
            write_run(root, label, seed, curve(TREE[label][0], TREE[label][1], seed))
    claims = build_report(root)["claims"]
    assert {c["verdict"] for c in claims} == {"cannot be judged"}
    assert all("3 paired seeds: a verdict needs at least 4" in c["reason"] for c in claims)
    for label in TREE:  # a fourth seed: judged again
        write_run(root, label, 3, curve(TREE[label][0], TREE[label][1], 3))
    assert "supported" in {c["verdict"] for c in build_report(root)["claims"]}


def test_the_premise_is_checked_per_run(tree_report):
    premise = tree_report["premise"]["ma-d"]["before_change_1_hunters"]
    assert premise["settled"] == "4/4" and premise["level"]["mean"] == pytest.approx(11.5, abs=0.05)


def test_files_written_pngs_and_markdown(tree_report, tmp_path):
    out = write_report(tree_report, tmp_path / "out")
    names = {p.name for p in out.iterdir()}
    assert {
        "summary.json",
        "summary.md",
        "curves_hunters.png",
        "curves_prey.png",
        "aw_weights.png",
    } <= names
    md = (out / "summary.md").read_text()
    assert "## Verdicts" in md and "| ace-d | 4 |" in md and "censored" in md
    # ACE-D settles sooner than MA-S here: its k rel. cell is negative, the speed claim's
    # estimate positive, and the header says which sign is sooner
    k_rel = tree_report["tables"][0]["teams"]["hunters"]["ace-d"]["vs_ma-s"]["k_rel"]["mean"]
    speed = next(c for c in tree_report["claims"] if c["key"] == "speed")
    assert k_rel < 0 and speed["stat"]["mean"] == pytest.approx(-k_rel)
    assert "vs MA-S: k rel. (< 0: sooner)" in md and "(k - k_MA-S) / k_MA-S" in md
    ace_row = next(line for line in md.splitlines() if line.startswith("| ace-d | 4 |"))
    assert ace_row.rstrip(" |").split("| ")[-1].startswith("-")
    assert json.loads((out / "summary.json").read_text())["reward"] == "shaped"


def test_beside_tree_is_reported_beside(tree_report, tmp_path):
    beside = {**copy.deepcopy(tree_report), "label": "MPE"}
    out = write_report(tree_report, tmp_path / "out", beside=beside)
    assert "## Beside: MPE" in (out / "summary.md").read_text()
    assert (out / "curves_hunters_beside.png").exists()


def test_partial_and_corrupt_runs_are_listed_never_averaged(tree):
    write_run(tree, "ma-d", 9, curve(0.0, 1.0, 0), summary=False)
    broken = tree / "es" / "seed0"
    broken.mkdir(parents=True)
    report = build_report(tree)
    problems = {e["run"]: e["problem"] for e in report["excluded"]}
    assert problems["ma-d/seed9"].startswith("partial") and problems["es/seed0"].startswith(
        "corrupt"
    )
    assert report["runs"]["ma-d"] == 4 and report["seeds"]["ma-d"] == [0, 1, 2, 3]


@pytest.mark.parametrize(
    ("name", "content", "problem"),
    [
        ("config.json", "[1, 2]", "corrupt: config.json holds a list, not an object"),
        ("summary.json", '"done"', "corrupt: summary.json holds a str, not an object"),
        ("summary.json", '{"changes": []}', "corrupt: summary.json gives no episode count"),
    ],
)
def test_a_record_holding_json_of_the_wrong_shape_is_listed_never_averaged(
    tree, name, content, problem
):
    """Valid JSON that is not the record's object (a hand-edited or truncated-then-rewritten
    file) is named in the exclusions like any corrupt record, not a traceback."""
    d = write_run(tree, "ma-d", 9, curve(22.0, 3000.0, 9))
    (d / name).write_text(content)
    report = build_report(tree)
    problems = {e["run"]: e["problem"] for e in report["excluded"]}
    assert problems["ma-d/seed9"].startswith(problem)
    assert report["seeds"]["ma-d"] == [0, 1, 2, 3]


def test_a_diverged_record_of_the_wrong_shape_still_says_it_diverged(tree):
    d = write_run(tree, "ma-d", 9, curve(22.0, 3000.0, 9), summary=False)
    (d / "diverged.json").write_text("[]")
    problems = {e["run"]: e["problem"] for e in build_report(tree)["excluded"]}
    assert problems["ma-d/seed9"].startswith("diverged: ? at episode ?")


def test_a_run_whose_evaluation_turns_non_finite_is_listed_never_averaged(tree):
    """A diverged run has no final level: it is excluded with its reason, as a partial run
    is, not reported as settled on the points before the breakdown nor dropped silently."""
    y = curve(29.0, 1000.0, 9)
    write_run(tree, "ace-d", 9, np.where(EP > 14_000, np.nan, y), aw=True)
    report = build_report(tree)
    problems = {e["run"]: e["problem"] for e in report["excluded"]}
    assert problems["ace-d/seed9"] == "non-finite evaluation: eval_TT_hunters at episode 14500"
    assert report["seeds"]["ace-d"] == [0, 1, 2, 3]
    row = report["tables"][0]["teams"]["hunters"]["ace-d"]
    assert row["n"] == row["final_level"]["n"] == 4


@pytest.mark.parametrize(
    ("field", "value"),
    [("reward", "sparse"), ("eval_every", 1000), ("backend", "mpe"), ("lr_actor", 0.001)],
)
def test_runs_of_different_protocols_are_refused_naming_them(tree, field, value):
    write_run(tree, "ma-d", 7, curve(22.0, 3000.0, 7), config={field: value})
    with pytest.raises(ConfigError, match=rf"different protocols.*{field}=.*ma-d/seed7"):
        build_report(tree)


def test_old_runs_without_the_reward_field_are_refused(tree):
    d = write_run(tree, "ma-d", 8, curve(22.0, 3000.0, 8))
    cfg = json.loads((d / "config.json").read_text())
    del cfg["reward"]
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match=r"reward=.*absent.*ma-d/seed8"):
        build_report(tree)


def test_refusals(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        build_report(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="holds no runs"):
        build_report(tmp_path / "empty")


def test_cli_report_exit_codes(tree, tmp_path, capsys):
    assert main(["report", str(tree), "--out", str(tmp_path / "r")]) == 0
    assert "supported" in capsys.readouterr().out
    assert main(["report", str(tmp_path / "missing")]) == 2


def test_cli_report_refuses_a_bad_out_or_beside_before_building(
    tree, tmp_path, capsys, monkeypatch
):
    """Both were found only after the main report's bootstraps (a minute at paper scale):
    a file for --out then stopped with a FileExistsError traceback."""
    import ace_torchrl.experiments.report as report_module

    def no_build(*args, **kwargs):
        raise AssertionError("the report was built before the refusal")

    monkeypatch.setattr(report_module, "build_report", no_build)
    blocker = tmp_path / "file"
    blocker.write_text("")
    for out in (blocker, blocker / "sub"):
        assert main(["report", str(tree), "--out", str(out)]) == 2
        assert f"--out={str(out)!r} cannot be a directory" in capsys.readouterr().err
    argv = ["report", str(tree), "--out", str(tmp_path / "r"), "--beside", str(tmp_path / "no")]
    assert main(argv) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["report", str(blocker)]) == 2
    assert f"runs directory {str(blocker)!r} is not a directory" in capsys.readouterr().err


def test_final_cross_play_and_aw_variants(tmp_path):
    root = tmp_path / "ablation"
    ev = {
        p: {"hunters": v, "prey": 0.0}
        for p, v in (("TT", 5.0), ("TR", 30.0), ("RT", 3.0), ("RR", 12.0))
    }

    def shifted(seed: int, tr: float, rt_prey: float) -> dict:  # cross-play differing by seed
        return {
            **ev,
            "TR": {"hunters": tr + 5 * seed, "prey": 0.0},
            "RT": {"hunters": 3.0, "prey": rt_prey + seed},
        }

    for seed in range(2):
        write_run(root, "ma-d", seed, curve(22.0, 3000.0, seed), final_eval=ev)
        write_run(root, "ace-d", seed, curve(29.0, 1000.0, seed), final_eval=shifted(seed, 30, 1))
        write_run(
            root,
            "ace-d-paper_signed",
            seed,
            curve(25.0, 1000.0, seed),
            config={"aw_mode": "paper_signed"},
            final_eval=shifted(seed, 32, 0.5),
        )
    report = build_report(root)
    assert report["final_eval"]["ace-d"]["TR"]["mean"] == 32.5
    rows = report["aw_variants"]["rows"]
    assert rows["ace-d-paper_signed"]["mode"] == "paper_signed"
    assert rows["ace-d"]["mode"] == report["aw_variants"]["default"]["mode"]
    assert (
        rows["ace-d"]["hunters_vs_ma-d"]["mean"]
        > rows["ace-d-paper_signed"]["hunters_vs_ma-d"]["mean"]
    )
    # paired over seeds against the default: 25 - 29 exactly, the seed offset cancelling
    vs = rows["ace-d-paper_signed"]["hunters_vs_default"]
    assert vs["mean"] == pytest.approx(-4.0, abs=0.1) and vs["n"] == 2
    assert rows["ace-d"]["hunters_vs_default"] is None
    # cross-play against the random opponent, paired: exactly +2 (TR) and -0.5 (RT, the prey)
    assert rows["ace-d-paper_signed"]["TR_vs_default"]["mean"] == pytest.approx(2.0)
    assert rows["ace-d-paper_signed"]["RT_vs_default"]["mean"] == pytest.approx(-0.5)
    assert rows["ace-d-paper_signed"]["RT_vs_default"]["n"] == 2
    assert rows["ace-d"]["TR_vs_default"] is None
    # the ace-d runs' records say which mode they ran (another version's default): the
    # table names it as the default they are, not this version's
    for seed in range(2):
        path = root / "ace-d" / f"seed{seed}" / "config.json"
        saved = json.loads(path.read_text())
        path.write_text(json.dumps({**saved, "resolved_settings": {"aw_mode": "one_plus"}}))
    variants = build_report(root)["aw_variants"]
    assert variants["rows"]["ace-d"]["mode"] == variants["default"]["mode"] == "one_plus"


def test_ace_d_against_the_non_paper_baselines(tmp_path):
    """``per`` / ``reset-buffer``: paired per change on both teams, plus the final cross-play."""
    root = tmp_path / "ablation"
    ev = {p: {"hunters": 10.0, "prey": -1.0} for p in ("TT", "TR", "RT", "RR")}
    for seed in range(4):
        write_run(root, "ma-d", seed, curve(22.0, 3000.0, seed), final_eval=ev)
        write_run(root, "ace-d", seed, curve(29.0, 1000.0, seed), final_eval=ev)
        # emptying the buffer lands as high as ACE-D: no clear effect either way
        write_run(
            root,
            "reset-buffer",
            seed,
            curve(29.0 + (-1) ** seed * 0.2, 1000.0, seed),
            final_eval={**ev, "TR": {"hunters": 10.0 + seed, "prey": 0.0}},
        )
    report = build_report(root)
    base = report["baselines"]
    assert base["present"] == ["reset-buffer"]
    rows = {(r["method"], r["against"]): r for r in base["rows"]}
    assert set(rows) == {("ace-d", "ma-d"), ("ace-d", "reset-buffer")}
    vs_mad, vs_reset = rows["ace-d", "ma-d"], rows["ace-d", "reset-buffer"]
    assert vs_mad["hunters_level"]["mean"] == pytest.approx(7.0, abs=0.1)
    assert vs_mad["hunters_level_effect"] == "helps" and vs_mad["prey_level_effect"] == "hurts"
    assert (
        vs_reset["hunters_level_effect"] == "no clear effect"
        and vs_reset["hunters_level"]["n"] == 4
    )
    # the final cross-play, paired: ACE-D's TR is 10 against 10 + seed, its RT the same
    assert vs_reset["TR_hunters"]["mean"] == pytest.approx(-1.5)
    assert vs_reset["TR_hunters_effect"] == "hurts"
    assert vs_reset["RT_prey"]["mean"] == 0 and vs_reset["RT_prey_effect"] == "no clear effect"
    text = markdown(report, [])
    assert "## ES, AW and ACE-D against MA-D and the non-paper baselines" in text
    assert "| 1 | ace-d | reset-buffer |" in text


def test_the_papers_numbers_are_transcribed_consistently():
    for preset, changes in PAPER.items():
        for change, rows in changes.items():
            for label, row in rows.items():
                assert row["trapped"] == (row["sigma"] <= -0.2), (preset, change, label)


def _platform(cpu: str, threads: int = 1) -> dict:
    return {
        "torch": "2.14.1",
        "torchrl": "0.15.0",
        "cpu": cpu,
        "cpu_capability": "AVX2",
        "torch_threads": threads,
    }


def test_runs_say_their_platform_and_a_seed_split_across_platforms_is_flagged(tree, tree_report):
    assert tree_report["platforms"] == {
        "seen": [{"platform": "not recorded", "runs": 12}],
        "mixed_seeds": [],
    }
    for path in tree.glob("*/seed*/summary.json"):
        summary = json.loads(path.read_text())
        other = path.parent.name == "seed2" and path.parent.parent.name == "ace-d"
        summary["platform"] = _platform("EPYC", threads=2 if other else 1)
        path.write_text(json.dumps(summary))
    report = build_report(tree)
    seen = {p["platform"]: p["runs"] for p in report["platforms"]["seen"]}
    assert seen == {
        "EPYC (AVX2), torch 2.14.1, TorchRL 0.15.0, 1 thread(s)": 11,
        "EPYC (AVX2), torch 2.14.1, TorchRL 0.15.0, 2 thread(s)": 1,
    }
    assert report["platforms"]["mixed_seeds"] == [2]
    text = markdown(report, [])
    assert "**Not paired by platform:** seed(s) 2 ran on more than one platform" in text
    assert "Not paired" not in markdown(tree_report, [])


def test_a_run_resumed_on_another_platform_is_flagged_by_its_stretches(tree):
    """summary.json's platform is the one a run ended on: a seed resumed at another thread
    count looked paired with its siblings. Its stretches (``platforms``) make it another
    platform."""
    for path in tree.glob("*/seed*/summary.json"):
        summary = json.loads(path.read_text())
        summary["platform"] = _platform("EPYC", threads=1)
        stretches = [{"from_episode": 0, **summary["platform"]}]
        if path.parent.name == "seed3" and path.parent.parent.name == "ace-d":
            stretches[0] = {"from_episode": 0, **_platform("EPYC", threads=2)}
            stretches.append({"from_episode": 20, **summary["platform"]})
        summary["platforms"] = stretches
        path.write_text(json.dumps(summary))
    report = build_report(tree)
    seen = {p["platform"]: p["runs"] for p in report["platforms"]["seen"]}
    one = "EPYC (AVX2), torch 2.14.1, TorchRL 0.15.0, 1 thread(s)"
    assert seen == {
        one: 11,
        f"EPYC (AVX2), torch 2.14.1, TorchRL 0.15.0, 2 thread(s); from episode 20: {one}": 1,
    }
    assert report["platforms"]["mixed_seeds"] == [3]
    # resumed from a checkpoint made before the stretches were kept (so they start at its
    # resume): paired by the platform it resumed on, as by the one it ended on before
    path = tree / "ma-d" / "seed1" / "summary.json"
    summary = json.loads(path.read_text())
    summary["platforms"][0]["from_episode"] = 40
    path.write_text(json.dumps(summary))
    assert build_report(tree)["platforms"]["mixed_seeds"] == [3]
    # TorchRL is part of a platform too
    summary["platforms"][0]["torchrl"] = "0.16.0"
    path.write_text(json.dumps(summary))
    assert build_report(tree)["platforms"]["mixed_seeds"] == [1, 3]


def test_a_seed_run_compiled_or_on_another_device_is_flagged_as_another_platform(tree):
    """compile=true or another device changes the floats as another CPU does: such a seed
    was paired silently before."""
    for path in tree.glob("*/seed*/summary.json"):
        summary = json.loads(path.read_text())
        summary["platform"] = _platform("EPYC", threads=1)
        path.write_text(json.dumps(summary))
    for label, seed, field in (("ace-d", 1, {"compile": True}), ("ma-d", 3, {"device": "cuda"})):
        path = tree / label / f"seed{seed}" / "config.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), **field}))
    report = build_report(tree)
    seen = {p["platform"]: p["runs"] for p in report["platforms"]["seen"]}
    assert seen == {
        "EPYC (AVX2), torch 2.14.1, TorchRL 0.15.0, 1 thread(s)": 10,
        "EPYC (AVX2), torch 2.14.1, TorchRL 0.15.0, 1 thread(s), compiled": 1,
        "EPYC (AVX2), torch 2.14.1, TorchRL 0.15.0, 1 thread(s), device cuda": 1,
    }
    assert report["platforms"]["mixed_seeds"] == [1, 3]


def _edit_metrics(run_dir, episode: int, column: str, delta: float) -> None:
    path = run_dir / "metrics.csv"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        if int(row["episodes"]) == episode:
            row[column] = str(float(row[column]) + delta)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_each_seed_is_checked_to_be_the_same_run_up_to_the_change(tree, tree_report):
    # ma-s, ma-d and ace-d train alike until the change: AW acts only from a change on (it
    # was a group of its own, so ACE-D's pairing with MA-D, the headline one, went unchecked)
    assert tree_report["pairing"] == {
        "groups": [["ace-d", "ma-d", "ma-s"]],
        "pairs": 8,
        "unpaired": [],
    }
    assert "8 of 8 runs are identical to their seed's reference" in markdown(tree_report, [])
    _edit_metrics(tree / "ma-s" / "seed1", 4_000, "hunters_return", 1e-3)  # training, before
    _edit_metrics(tree / "ma-s" / "seed2", 10_000, "eval_TT_prey", 1e-3)  # the change's point
    _edit_metrics(tree / "ma-s" / "seed3", 10_500, "eval_TT_hunters", 5.0)  # after: allowed
    _edit_metrics(tree / "ace-d" / "seed0", 500, "eval_TT_hunters", 5.0)  # AW's, before
    report = build_report(tree)
    assert report["pairing"]["unpaired"] == [
        {
            "run": "ace-d/seed0",
            "against": "ma-d/seed0",
            "seed": 0,
            "episode": 500,
            "change": CHANGE,
        },
        {
            "run": "ma-s/seed1",
            "against": "ma-d/seed1",
            "seed": 1,
            "episode": 4_000,
            "change": CHANGE,
        },
        {
            "run": "ma-s/seed2",
            "against": "ma-d/seed2",
            "seed": 2,
            "episode": 10_000,
            "change": CHANGE,
        },
    ]
    text = markdown(report, [])
    assert "5 of 8 runs are identical" in text
    assert "`ma-s/seed1` left `ma-d/seed1` at episode 4,000 (change at 10,000)" in text
    assert report["runs"] == tree_report["runs"]  # flagged, never dropped


def test_the_odd_run_is_named_even_when_it_is_ma_d(tree):
    for seed in range(4):  # a third method that trains alike until the change
        write_run(tree, "es", seed, curve(25.0, 2000.0, seed))
    _edit_metrics(tree / "ma-d" / "seed0", 2_000, "prey_return", 1e-3)
    pairing = build_report(tree)["pairing"]
    assert pairing["groups"] == [["ace-d", "es", "ma-d", "ma-s"]] and pairing["pairs"] == 12
    assert pairing["unpaired"] == [
        {
            "run": "ma-d/seed0",
            "against": "ace-d/seed0",
            "seed": 0,
            "episode": 2_000,
            "change": CHANGE,
        }
    ]


def test_a_speed_verdict_is_not_drawn_from_the_side_a_censored_k_leaves_open(tmp_path):
    # MA-S never settles on any seed: its k is the segment's length, a lower bound, so the
    # computed speed-up is a lower bound too. Before, the paired ratio of those numbers was
    # judged as if observed, and "contradicted" the paper's >= 23% claim.
    root = tmp_path / "ablation"
    ramp = np.where(EP > CHANGE, np.linspace(10, 60, len(EP)), 10.0)
    for seed in range(5):
        write_run(root, "ma-s", seed, ramp + seed)
        y = np.where(EP > 28_000, 60.0, np.where(EP > CHANGE, 10.0 + (EP - CHANGE) / 500, 10.0))
        write_run(root, "ace-d", seed, y + seed)  # settles late, after 18,000 episodes
    speed = next(c for c in build_report(root)["claims"] if c["key"] == "speed")
    assert speed["stat"]["censored"] == {"ace-d": [], "ma-s": [0, 1, 2, 3, 4]}
    assert speed["stat"]["high"] < 0.23  # the bare interval says "contradicted"
    assert speed["verdict"] == "cannot be judged"
    assert "MA-S never settled on seed(s) [0, 1, 2, 3, 4]" in speed["reason"]


def test_probability_of_improvement_is_paired_on_the_shared_seeds(tmp_path):
    root = tmp_path / "ablation"
    for seed in range(8):  # MA-D has 8 seeds, ACE-D 4, one above MA-D on each
        write_run(root, "ma-d", seed, curve(22.0 + 10 * (seed >= 4), 2000.0, seed))
    for seed in range(4):
        write_run(root, "ace-d", seed, curve(27.0, 2000.0, seed))
    row = build_report(root)["tables"][0]["teams"]["hunters"]["ace-d"]["vs_ma-d"]
    assert row["final_level_diff"]["seeds"] == [0, 1, 2, 3]
    assert row["prob_of_improvement"]["p"] == 1.0  # 0.5 against all 8 seeds before
    assert row["prob_of_improvement"]["n"] == [4, 4]


def test_uneven_seed_sets_are_named_in_the_summary(tmp_path):
    root = tmp_path / "ablation"
    for seed in range(5):
        write_run(root, "ma-d", seed, curve(22.0, 2000.0, seed))
    for seed in (0, 1, 3):
        write_run(root, "ace-d", seed, curve(27.0, 2000.0, seed))
    text = markdown(build_report(root), [])
    assert "**Uneven seeds:** `ace-d` lacks seed(s) 2, 4." in text
    assert "`ma-d` lacks" not in text
    even = tmp_path / "even"
    for label in ("ma-d", "ace-d"):
        for seed in range(3):
            write_run(even, label, seed, curve(22.0, 2000.0, seed))
    assert "Uneven seeds" not in markdown(build_report(even), [])


def test_runs_are_read_in_their_seeds_order(tmp_path):
    """seed10 sorted before seed2 as a string: a method's bootstrap resampled its runs in an
    order that was not the report's."""
    root = tmp_path / "ablation"
    for seed in range(12):
        write_run(root, "ma-d", seed, curve(22.0, 2000.0, seed))
    report = build_report(root)
    assert [r["seed"] for r in report["per_run"]["ma-d"]] == list(range(12))


def test_a_seed_recorded_twice_is_named_never_overwritten(tmp_path):
    root = tmp_path / "ablation"
    for seed in range(4):
        write_run(root, "ma-d", seed, curve(22.0, 2000.0, seed))
    (root / "ma-d" / "seed1").rename(root / "ma-d" / "seed01")  # a second spelling ...
    write_run(root, "ma-d", 1, curve(25.0, 2000.0, 1))  # ... beside a new seed1
    other = write_run(root, "ma-d", 7, curve(22.0, 2000.0, 7))
    config = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**config, "seed": 2}))  # says seed 2
    report = build_report(root)
    problems = {e["run"]: e["problem"] for e in report["excluded"]}
    assert "seed 1 is recorded by more than one run of ma-d" in problems["ma-d/seed01"]
    assert "ma-d/seed1" in problems
    assert problems["ma-d/seed7"] == "its directory says seed 7, its config.json seed 2"
    assert report["seeds"]["ma-d"] == [0, 2, 3]


def test_a_verdict_without_an_interval_says_why():
    """With 5 paired seeds the reason read as if seeds were missing; the cause is a zero
    baseline (a relative statistic with no value) or an interval with non-finite bounds."""
    from ace_torchrl.experiments.report.build import _verdict
    from ace_torchrl.metrics import paired_difference

    seeds = range(5)
    zero = paired_difference({s: 1.0 + s for s in seeds}, {s: 0.0 for s in seeds}, relative=True)
    v = _verdict(zero, 0.25)
    assert v["verdict"] == "cannot be judged" and "baseline's mean is 0" in v["reason"]
    one = _verdict(paired_difference({0: 1.0}, {0: 2.0}), 0.25)
    assert one["reason"] == "1 paired seed(s): no interval"


def test_cli_report_refuses_a_beside_tree_of_another_preset(tree, tmp_path, capsys, monkeypatch):
    import ace_torchrl.experiments.report as report_module

    def no_build(*args, **kwargs):
        raise AssertionError("the report was built before the refusal")

    other = tmp_path / "bunker"
    write_run(other, "ma-d", 0, curve(22.0, 3000.0, 0), config={"preset": "agents_bunker"})
    monkeypatch.setattr(report_module, "build_report", no_build)
    assert main(["report", str(tree), "--out", str(tmp_path / "r"), "--beside", str(other)]) == 2
    err = capsys.readouterr().err
    assert f"--beside {str(other)!r} holds runs of preset 'agents_bunker', not 'ablation'" in err


def _shape_of(tmp_path, before_change):
    """The report's curve shape of runs whose hunters follow ``before_change`` up to the
    change (20 points) and stay flat after it."""
    pre = np.asarray(before_change, dtype=float)
    hunters = np.concatenate([pre, np.full(len(EP) - len(pre), pre[-1])])
    root = tmp_path / "ablation"
    for seed in range(2):
        write_run(root, "ma-d", seed, hunters)
    return build_report(root)["shape"]["hunters"]


def test_a_marked_decline_is_the_drop_from_the_peak_to_the_change(tmp_path):
    """Not whether one step drops by a tenth of the range (it called a noisy rise to the
    change a decline, and a steady fall none)."""
    noisy_rise = np.linspace(0.5, 10.0, 20)
    noisy_rise[10] -= 1.5  # one dip of 16% of the range, then up to the peak at the change
    rise = _shape_of(tmp_path / "rise", noisy_rise)
    assert rise["peak_episode"] == CHANGE and rise["decline_before_change"] == 0.0
    assert not rise["marked_decline_before_change"]
    fall = _shape_of(tmp_path / "fall", np.linspace(48.0, 10.0, 20))  # steps of -2
    assert fall["decline_before_change"] == pytest.approx(1.0)
    assert fall["marked_decline_before_change"]
    text = markdown(build_report(tmp_path / "fall" / "ablation"), [])
    assert "a marked decline before the change (peak to change: 100% of its range before" in text


def test_evaluation_rows_out_of_order_are_a_corrupt_run(tree):
    """k and the windows are read from the rows' order: a hand-merged metrics.csv gave
    another k for the same points."""
    path = tree / "ma-d" / "seed0" / "metrics.csv"
    head, *rows = path.read_text().splitlines()
    rows[3], rows[30] = rows[30], rows[3]
    path.write_text("\n".join([head, *rows]) + "\n")
    problems = {e["run"]: e["problem"] for e in build_report(tree)["excluded"]}
    assert problems["ma-d/seed0"] == (
        "corrupt: metrics.csv's train rows are not in increasing episodes"
    )


def test_runs_evaluated_only_after_the_change_have_no_shape(tree):
    """The shape reads the curve up to the first change: with no evaluation there it raised
    an IndexError."""
    from ace_torchrl.experiments.report.build import _shape
    from ace_torchrl.experiments.report.runs import load_runs

    _, records = load_runs(tree)
    for r in records:
        late = r.eval["episodes"] > CHANGE
        r.eval = {k: v[late] for k, v in r.eval.items()}
    assert _shape(records) == {}


def test_a_ratio_to_a_baseline_near_0_cannot_be_judged(tmp_path):
    """MA-D's levels -1.4 to 1.6 (mean 0.1), ACE-D's 5 above on every seed: the ratio's
    resampled denominators come near 0 and, divided by their size, make it huge and
    positive, so its interval cleared 25% and the claim read "supported"."""
    from ace_torchrl.metrics import paired_difference

    root = tmp_path / "ablation"
    for label, level in (("ma-d", -1.4), ("ace-d", 3.6)):
        for seed in range(4):
            write_run(root, label, seed, curve(level, 1000.0, seed))
    (claim,) = [c for c in build_report(root)["claims"] if c["key"] == "reward"]
    stat = claim["stat"]
    assert stat["low"] > 0.25  # what "supported" was read from
    assert stat["baseline"]["low"] < 0 < stat["baseline"]["high"]
    assert claim["verdict"] == "cannot be judged"
    assert claim["reason"].startswith("the baseline's level is not told from 0, its 95% interval")
    # a baseline clear of 0: judged as before
    clear = paired_difference(
        {0: 12.0, 1: 13.0, 2: 14.0}, {0: 9.0, 1: 10.0, 2: 11.0}, relative=True
    )
    assert clear["baseline"]["low"] > 0 and clear["low"] > 0
    assert "baseline" not in paired_difference({0: 1.0, 1: 2.0}, {0: 0.5, 1: 1.0})


def test_a_folder_named_after_a_method_holding_another_methods_runs_is_refused(tree):
    """A report reads ``ma-s/`` as MA-S (the speed claim's baseline): MA-D's runs copied
    there by hand were judged as MA-S's, sigma of MA-D against itself."""
    config = tree / "ma-s" / "seed2" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "method": "ma-d"}))
    with pytest.raises(ConfigError, match=r"ma-s/seed2 in .* is a run of method 'ma-d'"):
        build_report(tree)


def test_a_label_whose_seeds_ran_other_method_options_is_refused(tree):
    """A merged tree put an ``aw_mode=one_plus`` seed among ``ace-d``'s robust ones: pooled
    and judged as one method before. ``None`` and the default it stands for are one run."""
    config = tree / "ace-d" / "seed0" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "aw_mode": "robust"}))
    build_report(tree)  # aw_mode null elsewhere: the same run
    config = tree / "ace-d" / "seed1" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "aw_mode": "one_plus"}))
    with pytest.raises(
        ConfigError, match=r"the seeds of 'ace-d' .* \(aw_mode differ; aw_mode='robust': seed0"
    ):
        build_report(tree)


def test_the_k_rel_column_names_its_censored_seeds(tree_report):
    """A seed that never settled has k censored at its segment's length, a lower bound: the
    column counted it as observed, unmarked (only the Kaplan-Meier column said so)."""
    import copy

    report = copy.deepcopy(tree_report)
    row = report["tables"][0]["teams"]["hunters"]["ace-d"]
    assert "(censored:" not in markdown(report, [])  # every seed settled
    row["vs_ma-s"]["k_rel"]["censored"] = {"ace-d": [2], "ma-s": [1, 3]}
    line = next(x for x in markdown(report, []).splitlines() if x.startswith("| ace-d |"))
    assert line.endswith("(censored: ace-d 2; ma-s 1, 3) |")
