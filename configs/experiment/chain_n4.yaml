# @package _global_
# A chain of 4 equal masses, springs and dampers (the paper's values: m = 1, k = 1, c = 0.1), goals
# 0.5, 1.0, ... (mass i at 0.5 i: the static forces are 0 except 0.5 on the last mass, well inside the
# limits). One of the chain presets of sweeps/chain.yaml (results/chain/).
plant:
  mass: [1.0, 1.0, 1.0, 1.0]
  damping: [0.1, 0.1, 0.1, 0.1]
  stiffness: [1.0, 1.0, 1.0, 1.0]
  init_position: [0.0, 0.0, 0.0, 0.0]
  init_velocity: [0.0, 0.0, 0.0, 0.0]
agent:
  goal_mean: [0.5, 1.0, 1.5, 2.0]
  goal_var: [1.0, 1.0, 1.0, 1.0]
conditions: [coupled, neighbours, uncoupled]
