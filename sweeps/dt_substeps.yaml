# @package _global_
# Integration step at a fixed agent-step time of 1.2 s: dt = 1.2 / substeps.
#   carx-jax -m +sweep=dt_substeps
episodes: 2000
plant:
  dt: ${carx_div:1.2,${plant.substeps}}
hydra:
  sweeper:
    params:
      plant.substeps: 12,30,60,120,240,480
