"""Integrations of the ACE-D components with other libraries.

* :mod:`ace_torchrl.integrations.benchmarl`: ACE-D as a BenchMARL algorithm
  (``maddpg_ace``), the dynamic ``simple_tag`` presets as BenchMARL tasks (``ace/<preset>``)
  and the callback that fires their changes. Needs ``pip install ace-torchrl[benchmarl]``.
"""
