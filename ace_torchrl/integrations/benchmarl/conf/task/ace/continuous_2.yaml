# The dynamic simple_tag preset "continuous_2" (ace_torchrl.envs.PRESETS) as a BenchMARL task.
# Its changes are fired by ace_torchrl.integrations.benchmarl.EnvChangeCallback.
defaults:
  - ace_continuous_2_config
  - _self_

backend: "vmas"      # vmas | mpe
episodes: null       # scale the preset's change schedule to this many episodes (null: the preset's)
max_steps: 25
reward: null         # shaped | sparse (null: the preset's)
mpe_faithful: null   # vmas only (null: the preset's)
