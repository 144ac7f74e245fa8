# @package _global_
# Control prior precision.
#   carx-jax -m +sweep=eta
episodes: 2000
hydra:
  sweeper:
    params:
      agent.eta: 0.0,1e-4,1e-3,1e-2,1e-1,1.0
