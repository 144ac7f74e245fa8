# @package _global_
# The baselines on a chain of three masses, where coupling matters more (results/baselines/):
# the paper's masses, springs and dampers extended by a third, goals (1, 2, 3).
defaults:
  - baselines
# pid: the gains tuned on this chain (configs/condition/pid_chain3.yaml), under the name pid.
conditions: [coupled, uncoupled, qcr, qcr_uncoupled, cautious, cautious_uncoupled, probing, probing_uncoupled,
             explore, explore_uncoupled,
             lqg, mpc, {name: pid, preset: pid_chain3}, zero]
plant:
  mass: [1.0, 1.0, 1.0]
  damping: [0.1, 0.1, 0.1]
  stiffness: [1.0, 1.0, 1.0]
  init_position: [0.0, 0.0, 0.0]
  init_velocity: [0.0, 0.0, 0.0]
agent:
  goal_mean: [1.0, 2.0, 3.0]
  goal_var: [1.0, 1.0, 1.0]
