# @package _global_
# Every baseline beside the paper's agents, on the same seeds (issue 11, results/baselines/):
#   carx-jax -m experiment=baselines,baselines_chain3,baselines_published hydra.sweep.dir=results/baselines \
#     'hydra.sweep.subdir=${hydra.runtime.choices.experiment}'
# The known-model ceiling (lqg, mpc), a tuned PID, the same Bayesian ARX agents with other
# objectives (the dual-control family), and the floors (zero, constant); all paired against coupled.
conditions: [coupled, uncoupled, qcr, qcr_uncoupled, cautious, cautious_uncoupled, probing, probing_uncoupled,
             explore, explore_uncoupled,
             lqg, mpc, pid, zero, constant]
output:
  figure_episode: 0
