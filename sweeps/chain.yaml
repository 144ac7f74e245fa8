# @package _global_
# What coupling buys as the chain grows: N = 2, 3, 4, 6, 8 equal masses (configs/experiment/chain_n*.yaml),
# each job running full coupling (coupled), neighbours only (neighbours) and none (uncoupled) on common
# noise, so the coupling comparison is paired inside each job.
#   carx-jax -m +sweep=chain hydra.sweep.dir=results/chain
episodes: 5000
output:
  figures: false
hydra:
  sweeper:
    params:
      experiment: chain_n2,chain_n3,chain_n4,chain_n6,chain_n8
