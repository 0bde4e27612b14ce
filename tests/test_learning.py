"""Slow: MADDPG co-evolution really learns, judged by cross-play (run with `make test-slow`).

In co-evolution each team's return also falls as the other team improves, so the returns
of the training curves say little. Cross-play against uniformly random opponents does:
trained hunters must catch random prey far more than random hunters do, and trained prey
must be caught by random hunters less than random prey are. Plain VMAS simple_tag (walls,
no boundary penalty), the setting of the reference numbers in the runner's issue, with the
package's default (shaped) reward.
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
    # The default reward is the shaped one (#10): the hunters' return adds -0.1 x their
    # distance to the prey per step to the 10 per capture, so random hunters score about 0 or
    # below and "twice random" (the sparse reward's bar) would pass with no learning at all.
    # The bars are in captures: trained hunters gain one capture per episode over random ones
    # against random prey (measured: +15.3), and trained prey cost random hunters a quarter of
    # one (measured: 5.8).
    assert final["TR"]["hunters"] >= random_vs_random + 10.0, final  # trained hunters, random prey
    assert final["RT"]["hunters"] <= random_vs_random - 2.5, final  # random hunters, trained prey
