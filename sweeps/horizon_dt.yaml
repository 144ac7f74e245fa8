# @package _global_
# Does a longer horizon make the agents less sensitive to the step size (the paper's Discussion)?
# Agent steps of 0.6, 1.2 (the paper's) and 2.4 s through plant.substeps at dt = 0.01, times H = 1, 3, 5
# (projected Newton, Jacobi, 3 nested iterations). The run keeps 108 s of plant time: 180, 90 and 45 steps.
#   carx-jax -m +sweep=horizon_dt hydra.sweep.dir=results/horizon_dt
#   python -m carx_jax.report results/horizon_dt
episodes: 2000
agent:
  optimizer: newton
steps: ${carx_steps:108,${carx_div:${plant.substeps},100}}
output:
  figures: false
hydra:
  sweeper:
    params:
      plant.substeps: 60,120,240
      agent.horizon: 1,3,5
