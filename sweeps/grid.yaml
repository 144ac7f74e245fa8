# @package _global_
# Control grid size.
#   carx-jax -m +sweep=grid
episodes: 2000
hydra:
  sweeper:
    params:
      agent.n_grid: 11,51,101,201,501,999,2001
