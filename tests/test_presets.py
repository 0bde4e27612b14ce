"""The paper's six settings as data, and their pictures."""

from __future__ import annotations

import pytest

from ace_torchrl.envs import PRESETS, Phase, get_preset

PAPER = {
    "ablation": (30_000, (10_000,)),
    "obstacles": (30_000, (10_000,)),
    "agents_bunker": (30_000, (10_000,)),
    "compound": (30_000, (10_000,)),
    "continuous_1": (60_000, (10_000, 35_000)),
    "continuous_2": (60_000, (30_000, 40_000)),
}


def test_the_six_settings_with_the_papers_schedules():
    assert set(PRESETS) == set(PAPER)
    for name, (episodes, changes) in PAPER.items():
        p = get_preset(name)
        assert (p.schedule.num_episodes, p.schedule.change_episodes) == (episodes, changes)
        assert len(p.phases) == len(changes) + 1
        assert p.env_options["mpe_faithful"] is True
        assert len(set(p.phases)) == len(p.phases), "every change must change something"


def test_what_changes_is_what_the_paper_says():
    ab = get_preset("ablation").phases
    assert ab[0].prey != ab[1].prey and ab[0].hunters == ab[1].hunters == Phase().hunters
    ob = get_preset("obstacles").phases
    assert ob[0].obstacles != ob[1].obstacles and ob[0].prey == ob[1].prey
    bunker = get_preset("agents_bunker").phases
    assert all(p.bunker is not None for p in bunker)
    compound = get_preset("compound").phases
    assert compound[0].obstacles == compound[1].hunters  # box B
    assert get_preset("continuous_1").phases == get_preset("continuous_2").phases


def test_unknown_preset():
    with pytest.raises(ValueError, match=r"preset must be one of \['ablation'"):
        get_preset("ablations")


def test_with_episodes_scales_and_keeps_the_rest():
    p = get_preset("continuous_1").with_episodes(600)
    assert (
        p.schedule.change_episodes == (100, 350) and p.phases == get_preset("continuous_1").phases
    )


@pytest.mark.parametrize("name", sorted(PAPER))
def test_plot_writes_a_png(tmp_path, name):
    path = get_preset(name).plot(tmp_path / "sub" / f"{name}.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
