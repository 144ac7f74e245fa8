# @package _global_
# Memory lengths 1..4 each (64 jobs).
#   carx-jax -m +sweep=memory
episodes: 500
hydra:
  sweeper:
    params:
      agent.memory_y: 1,2,3,4
      agent.memory_u: 1,2,3,4
      agent.memory_other_y: 1,2,3,4
