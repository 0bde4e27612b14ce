"""The dynamic envs as other TorchRL code sees them: specs and imports (issue #13, break 5)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from torchrl.envs.utils import check_env_specs

from ace_torchrl.envs import HUNTER_GROUP, PREY_GROUP, make_tag_env

GROUPS = (HUNTER_GROUP, PREY_GROUP)


@pytest.mark.parametrize("backend", ["vmas", "mpe"])
def test_done_flags_are_done_specs_not_observations(backend):
    env = make_tag_env(backend, num_envs=2, seed=0)
    for group in GROUPS:
        observed = set(env.full_observation_spec[group].keys())
        assert observed == {"observation", "episode_reward"}, observed
        assert (group, "done") in env.done_keys and (group, "terminated") in env.done_keys
    check_env_specs(env)  # every output key has a spec, and they agree
    td = env.rand_step(env.reset())
    for group in GROUPS:  # the group flags are the root flags, expanded to the agents
        done = td["next", group, "done"]
        assert done.shape[-2:] == (env.full_action_spec[group, "action"].shape[-2], 1)
        assert (done == td["next", "done"].unsqueeze(-2)).all()


def test_vmas_backend_never_imports_mpe2_or_pettingzoo():
    code = (
        "import sys\n"
        "from ace_torchrl.envs import make_tag_env\n"
        "import ace_torchrl.experiments\n"
        "env = make_tag_env('vmas', num_envs=2, seed=0)\n"
        "env.rollout(3)\n"
        "print(sorted(m for m in ('mpe2', 'pettingzoo') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


def test_mpe_names_still_import_from_the_package():
    from ace_torchrl.envs import MPEDynamicTag, MPETagEnv
    from ace_torchrl.envs.mpe_tag import MPETagEnv as direct

    assert MPETagEnv is direct and MPEDynamicTag.__name__ == "MPEDynamicTag"
    with pytest.raises(AttributeError, match="no attribute 'NotAnEnv'"):
        from ace_torchrl import envs

        _ = envs.NotAnEnv
