"""Slow: MADDPG co-evolution really learns, judged by cross-play (run with `make test-slow`).

In co-evolution each team's return also falls as the other team improves, so the returns
of the training curves say little. Cross-play against uniformly random opponents does:
trained hunters must catch random prey far more than random hunters do, and trained prey
must be caught by random hunters less than random prey are. Plain VMAS simple_tag (walls,
no boundary penalty), the setting of the reference numbers in the runner's issue.
"""

from __future__ import annotations

import pytest

from ace_torchrl.experiments import Run, TrainConfig


@pytest.mark.slow
def test_maddpg_learns_both_teams_by_cross_play(tmp_path):
    config = TrainConfig(
        preset="ablation",
        method="ma-d",
        backend="vmas",
        episodes=30_000,
        eval_episodes=200,
        env_options={"mpe_faithful": False},
        run_dir=str(tmp_path / "run"),
        progress=False,
    )
    final = Run(config).run().summary["final_eval"]
    random_vs_random = final["RR"]["hunters"]
    assert final["TR"]["hunters"] >= 2 * random_vs_random, final  # trained hunters, random prey
    assert final["RT"]["hunters"] < random_vs_random, final  # random hunters, trained prey
