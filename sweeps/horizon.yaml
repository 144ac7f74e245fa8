# @package _global_
# What planning ahead buys: horizon H = 1, 2, 3, 5, 10 (projected Newton, Jacobi, 3 nested iterations),
# each job running the coupled and uncoupled agents on common noise; every job uses the same seed, so
# episode e meets the same noise at every H and the comparisons across H are paired too.
#   carx-jax -m +sweep=horizon hydra.sweep.dir=results/horizon
#   python -m carx_jax.report results/horizon
episodes: 2000
agent:
  optimizer: newton
output:
  figures: false
hydra:
  sweeper:
    params:
      agent.horizon: 1,2,3,5,10
