# ACE-D: BenchMARL's MADDPG with Experience Screening and Adaptive Weighting
# (ace_torchrl.integrations.benchmarl.MaddpgAceConfig). Both off is BenchMARL's MADDPG.
defaults:
  - maddpg_ace_config
  - _self_

share_param_critic: True
loss_function: "l2"
delay_value: True
use_tanh_mapping: True

screening: True          # Experience Screening: sample only post-change data until it fills the buffer
min_window: null         # null: one minibatch (off_policy_train_batch_size)
adaptive_weighting: True # Adaptive Weighting of the actor loss after a change
aw_mode: "robust"        # paper_signed | one_plus | robust
aw_reward: "return_to_go" # step | return_to_go | episode_return
aw_m: 100                # episodes per benchmark refresh
aw_max_duration: null    # AW switches off at the latest this many episodes after a change (null: no limit)
aw_stop: "steady"        # steady: a group's AW switches off once its team's curve settles; never
