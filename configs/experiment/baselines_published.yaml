# @package _global_
# The baselines under the authors' published code (its plant update and EFE scaling, see
# experiment=published_code), on the same seeds (results/baselines/).
defaults:
  - baselines
  - published_code
# pid: the gains tuned on this plant (configs/condition/pid_published.yaml); constant: the static
# control that holds the goals (1, 2) under this plant update (its fixed point; doubled static gain).
conditions: [coupled, uncoupled, qcr, qcr_uncoupled, cautious, cautious_uncoupled, probing, probing_uncoupled,
             explore, explore_uncoupled,
             lqg, mpc, {name: pid, preset: pid_published}, zero,
             {name: constant, preset: constant, settings: {u: [0.000125, 0.49988]}}]
