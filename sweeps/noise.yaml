# @package _global_
# Observation noise variance from 1e-7 to 1e-2.
#   carx-jax -m +sweep=noise
episodes: 2000
hydra:
  sweeper:
    params:
      plant.obs_noise_var: 1e-7,1e-6,1e-5,1e-4,1e-3,1e-2
