"""The AW benchmark and the rew_i values it reads (step reward, return-to-go, episode return)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ace_torchrl.envs import make_tag_env
from ace_torchrl.objectives import (
    RewardBenchmark,
    TeamRewardBenchmarks,
    add_return_keys,
    episode_values,
)


def ep(*values: float) -> torch.Tensor:
    return torch.tensor(values)


class TestRewardBenchmark:
    def test_refreshes_every_m_episodes_over_the_last_m(self):
        b = RewardBenchmark(m=4)
        assert not b.add_episodes([ep(1.0), ep(2.0), ep(3.0)])
        assert b.value is None and b.stats is None
        assert b.add_episodes([ep(4.0), ep(5.0)])  # 5 seen, refresh on the last 4
        assert b.value == pytest.approx(3.5)
        assert not b.add_episodes([ep(100.0)])  # 1 since refresh: unchanged
        assert b.value == pytest.approx(3.5)
        assert b.add_episodes([ep(0.0)] * 3)  # 1 + 3 = 4 since the refresh
        assert b.value == pytest.approx(25.0)  # mean of [100, 0, 0, 0]
        assert b.stats.median == 0.0

    def test_on_change_restarts(self):
        b = RewardBenchmark(m=2)
        b.add_episodes([ep(1.0), ep(1.0)])
        b.on_change()
        assert b.value is None and b.episodes_since_change == 0 and b.num_changes == 1
        b.add_episodes([ep(3.0)])
        assert b.value is None  # not the old phase's benchmark, not one episode's

    @pytest.mark.parametrize("reward", ["step", "return_to_go", "episode_return"])
    def test_update_from_an_env_batch_on_the_same_scale(self, reward):
        env = make_tag_env("vmas", num_envs=6, seed=0, max_steps=25)
        batch = add_return_keys(env.rollout(25), ["adversary", "agent"], gamma=0.9)
        b = RewardBenchmark(m=6, reward=reward)
        assert b.update(batch, "adversary")
        key = {"step": "reward"}.get(reward, reward)
        values = batch["next", "adversary", key]
        if reward == "episode_return":
            values = values[:, -1]  # one value per agent and episode
        assert b.value == pytest.approx(values.mean().item(), rel=1e-5)
        assert b.stats.median == pytest.approx(values.reshape(-1).median().item(), rel=1e-5)

    def test_bad_input(self):
        for m in (0, -1, 2.0, True):
            with pytest.raises(ValueError, match="m must be an int >= 1"):
                RewardBenchmark(m)
        with pytest.raises(ValueError, match="reward must be one of"):
            RewardBenchmark(2, reward="discounted")

    def test_state_round_trip(self):
        b = RewardBenchmark(m=3, reward="step")
        b.add_episodes([ep(1.0, 2.0), ep(3.0), ep(4.0)])
        c = RewardBenchmark(m=1, reward="step")
        c.load_state_dict(b.state_dict())
        assert c.m == 3 and c.stats == b.stats and c.value == b.value
        assert [v.tolist() for v in c.state_dict()["recent"]] == [[1.0, 2.0], [3.0], [4.0]]

    def test_a_state_missing_any_key_is_refused_naming_it(self):
        # load_state_dict checks a fixed list of keys: every key state_dict writes
        state = RewardBenchmark(m=2).state_dict()
        for key in state:
            partial = {k: v for k, v in state.items() if k != key}
            with pytest.raises(ValueError, match=rf"the state lacks \['{key}'\]"):
                RewardBenchmark(m=2).load_state_dict(partial)

    def test_a_state_for_another_reward_is_refused(self):
        # the AW loss reads the reward its benchmark was built for: a window of return-to-go
        # values restored under a loss that reads per-step rewards would weigh one against
        # the other's statistics
        b = RewardBenchmark(m=3, reward="return_to_go")
        b.add_episodes([ep(1.0, 2.0)])
        c = RewardBenchmark(m=3, reward="step")
        with pytest.raises(
            ValueError,
            match=r"saved with reward='return_to_go', this "
            r"benchmark has reward='step'",
        ):
            c.load_state_dict(b.state_dict())
        assert c.stats is None  # nothing restored

    def test_a_state_of_another_shape_is_refused_naming_it(self):
        """A bare KeyError ('hunters', 'reward') before, from inside a loss's load_state_dict."""
        teams = TeamRewardBenchmarks({"adversary": 2, "agent": 1}, m=1)
        other = TeamRewardBenchmarks({"hunters": 2, "prey": 1}, m=1)
        with pytest.raises(
            ValueError,
            match=r"saved for teams \['adversary', 'agent'\], these .*\['hunters', 'prey'\]",
        ):
            other.load_state_dict(teams.state_dict())
        with pytest.raises(
            ValueError,
            match=r"lacks \[.*'reward'.*\]: it is not a RewardBenchmark's \(a TeamRewardBenchmarks state",
        ):
            RewardBenchmark(1).load_state_dict(teams.state_dict())
        TeamRewardBenchmarks({"agent": 1, "adversary": 2}, m=1).load_state_dict(teams.state_dict())

    def test_teams_read_out_per_agent(self):
        teams = TeamRewardBenchmarks({"adversary": 2, "agent": 1}, m=1, reward="step")
        teams.benchmarks["agent"].add_episodes([ep(-1.0, -3.0)])
        assert torch.isnan(teams.value[:2]).all() and teams.value[2] == -2.0
        assert teams.stats.median[2] == -3.0  # torch's lower median


class TestReturnKeys:
    def batch(self, rewards, dones, summed=None) -> TensorDict:
        r = torch.tensor(rewards).reshape(1, -1, 1, 1)
        nxt = {"done": torch.tensor(dones).reshape(1, -1, 1), "a": {"reward": r}}
        if summed is not None:
            nxt["a"]["episode_reward"] = torch.tensor(summed).reshape(1, -1, 1, 1)
        return TensorDict({"next": nxt}, [1, len(rewards)])

    def test_return_to_go_and_episode_return(self):
        td = add_return_keys(
            self.batch([1.0, 2.0, 3.0, 4.0, 5.0], [False, True, False, True, False]),
            ["a"],
            gamma=0.5,
        )
        rtg = td["next", "a", "return_to_go"].flatten().tolist()
        assert rtg[:4] == [2.0, 2.0, 5.0, 4.0] and rtg[4] != rtg[4]  # the cut episode: NaN
        ret = td["next", "a", "episode_return"].flatten().tolist()
        assert ret[:4] == [3.0, 3.0, 7.0, 7.0] and ret[4] != ret[4]

    def test_episode_return_from_reward_sum_spans_batches(self):
        # the first episode began in an earlier batch: RewardSum's total (10) is exact
        td = add_return_keys(
            self.batch([1.0, 2.0, 3.0], [False, True, True], summed=[9.0, 11.0, 3.0]),
            ["a"],
            gamma=1.0,
        )
        assert td["next", "a", "episode_return"].flatten().tolist() == [11.0, 11.0, 3.0]

    def test_episode_values_groups_steps_by_episode(self):
        td = self.batch([1.0, 2.0, 3.0, 4.0, 5.0], [False, True, False, True, False])
        parts = episode_values(td, ("next", "a", "reward"))
        assert [p.tolist() for p in parts] == [[1.0, 2.0], [3.0, 4.0]]
        per_episode = episode_values(td, ("next", "a", "reward"), per_episode=True)
        assert [p.tolist() for p in per_episode] == [[2.0], [4.0]]
