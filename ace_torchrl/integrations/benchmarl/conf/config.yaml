# The primary config of `python -m ace_torchrl.integrations.benchmarl`: BenchMARL's own
# (benchmarl/conf/config.yaml), with BenchMARL's conf on the search path beside this one, so
# every BenchMARL algorithm, task, model and experiment option is available, plus
# algorithm=maddpg_ace and task=ace/<preset>.
defaults:
  - experiment: base_experiment
  - algorithm: ???
  - task: ???
  - model: layers/mlp
  - model@critic_model: layers/mlp
  - _self_

hydra:
  searchpath:
    - pkg://benchmarl.conf

seed: 0
