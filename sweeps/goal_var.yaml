# @package _global_
# Goal prior variance (the same for both agents).
#   carx-jax -m +sweep=goal_var
episodes: 2000
hydra:
  sweeper:
    params:
      agent.goal_var: choice([0.1,0.1],[0.3,0.3],[1.0,1.0],[3.0,3.0],[10.0,10.0])
