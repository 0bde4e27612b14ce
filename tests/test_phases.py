"""Region, Phase and ChangeSchedule: validation, serialisation, semantics."""

from __future__ import annotations

import json
import math

import pytest

from ace_torchrl.envs import ChangeSchedule, Phase, Region
from ace_torchrl.envs.phases import check_phases


class TestRegion:
    def test_defaults_match_simple_tag(self):
        assert Region.whole_map().bounds == (-1.0, -1.0, 1.0, 1.0)
        assert Region.obstacle_default().bounds == pytest.approx((-0.9, -0.9, 0.9, 0.9))

    def test_contains_borders_included(self):
        box = Region((-1.0, -1.0), (-0.5, -0.5))
        assert box.contains(-0.5, -1.0)
        assert not box.contains(-0.49, -0.7)

    @pytest.mark.parametrize(
        "low, high, words",
        [
            ((0.0, 0.0), (0.0, 0.5), "low must be < high"),
            ((0.5, 0.0), (0.2, 0.5), "on x"),
            ((0.0, 0.6), (0.5, 0.5), "on y"),
            ((-1.2, 0.0), (0.5, 0.5), "inside the arena"),
            ((0.0, 0.0), (0.5, 1.01), "inside the arena"),
            ((0.0, math.nan), (0.5, 0.5), "finite"),
            ((0.0,), (0.5, 0.5), "Region.low"),
            ("ab", (0.5, 0.5), "Region.low"),
        ],
    )
    def test_bad_regions_refused(self, low, high, words):
        with pytest.raises(ValueError, match=words):
            Region(low, high)

    def test_dict_round_trip_is_json(self):
        box = Region((-0.2, -0.6), (0.2, -0.2), "bunker")
        data = json.loads(json.dumps(box.to_dict()))
        assert Region.from_dict(data) == box


class TestPhase:
    def test_defaults(self):
        p = Phase()
        assert p.hunters == Region.whole_map() and p.prey == Region.whole_map()
        assert p.obstacles == Region.obstacle_default() and p.bunker is None

    def test_dicts_accepted_for_regions(self):
        p = Phase(prey={"low": [-1, -1], "high": [0, 0]})
        assert isinstance(p.prey, Region) and p.prey.high == (0.0, 0.0)

    def test_round_trip(self):
        p = Phase(
            prey=Region((-1, -1), (0, 0)), bunker=Region((0, 0), (0.3, 0.3)), name="x", num_prey=3
        )
        assert Phase.from_dict(json.loads(json.dumps(p.to_dict()))) == p

    def test_unknown_key_and_group(self):
        with pytest.raises(ValueError, match="unknown keys"):
            Phase.from_dict({"hunter": None})
        with pytest.raises(ValueError, match="group must be one of"):
            Phase().region("landmarks")

    @pytest.mark.parametrize("bad", [-1, 1.5, True, "3"])
    def test_bad_counts(self, bad):
        with pytest.raises(ValueError, match="num_prey"):
            Phase(num_prey=bad)

    def test_bad_region_type(self):
        with pytest.raises(ValueError, match="prey must be a Region"):
            Phase(prey=(0, 0, 1, 1))


class TestCheckPhases:
    def test_counts_must_agree(self):
        phases = [Phase(num_prey=3), Phase(num_prey=1)]
        with pytest.raises(ValueError, match=r"phases\[1\]\.num_prey=1 differs"):
            check_phases(phases, num_hunters=3, num_prey=3, num_obstacles=2)

    def test_empty_and_wrong_type(self):
        with pytest.raises(ValueError, match="at least one Phase"):
            check_phases([], num_hunters=3, num_prey=3, num_obstacles=2)
        with pytest.raises(ValueError, match=r"phases\[0\] must be a Phase"):
            check_phases([{"prey": None}], num_hunters=3, num_prey=3, num_obstacles=2)

    def test_single_phase_accepted(self):
        assert check_phases(Phase(), num_hunters=1, num_prey=1, num_obstacles=0) == (Phase(),)


class TestChangeSchedule:
    def test_phase_at(self):
        s = ChangeSchedule(60_000, (10_000, 35_000))
        assert [s.phase_at(e) for e in (0, 9_999, 10_000, 34_999, 35_000, 59_999)] == [
            0,
            0,
            1,
            1,
            2,
            2,
        ]
        assert s.num_phases == 3
        for bad in (-1, 2.5, True):  # 2.5 was phase 0
            with pytest.raises(ValueError, match="episode must be an int >= 0"):
                s.phase_at(bad)

    @pytest.mark.parametrize(
        "episodes, changes, words",
        [
            (100, (50, 50), "strictly increasing"),
            (100, (60, 40), "strictly increasing"),
            (100, (100,), "outside the run"),
            (100, (150,), "outside the run"),
            (100, (0,), "outside the run"),
            (0, (), "num_episodes must be >= 1"),
            (10.0, (), "num_episodes must be an int"),
            (100, (5.5,), r"change_episodes\[0\] must be an int"),
            (100, 50, "sequence of ints"),
            (100, {60, 40}, "sequence of ints"),  # a set's order is incidental
        ],
    )
    def test_bad_schedules_refused(self, episodes, changes, words):
        with pytest.raises(ValueError, match=words):
            ChangeSchedule(episodes, changes)

    def test_round_trip(self):
        s = ChangeSchedule(30_000, (10_000,))
        assert ChangeSchedule.from_dict(json.loads(json.dumps(s.to_dict()))) == s

    @pytest.mark.parametrize(
        "data, words",
        [
            ({"num_episodes": 30_000.5, "change_episodes": [10_000]}, "num_episodes must be"),
            ({"num_episodes": 30_000, "change_episodes": [10_000.7]}, r"change_episodes\[0\]"),
        ],
    )
    def test_from_dict_refuses_what_the_constructor_refuses(self, data, words):
        with pytest.raises(ValueError, match=words):  # truncated to ints before
            ChangeSchedule.from_dict(data)
        with pytest.raises(ValueError, match="unknown keys"):
            ChangeSchedule.from_dict({"num_episodes": 3, "changes": [1]})

    def test_scaled_proportionally(self):
        s = ChangeSchedule(60_000, (10_000, 35_000))
        assert s.scaled(600).change_episodes == (100, 350)
        assert s.scaled(120_000).change_episodes == (20_000, 70_000)

    def test_scaled_keeps_changes_distinct_and_inside(self):
        s = ChangeSchedule(60_000, (30_000, 30_001))
        short = s.scaled(3)
        assert short.change_episodes == (1, 2) and short.num_episodes == 3
        with pytest.raises(ValueError, match="too short"):
            s.scaled(2)
