# @package _global_
# Coupling x integrator: every job runs both conditions (coupled, uncoupled) on
# common noise, so the coupling axis is inside each job; the plant update is swept.
#   carx-jax -m +sweep=coupling_integrator
episodes: 2000
hydra:
  sweeper:
    params:
      plant.integrator: verlet,exact,legacy
      agent.efe_form: paper,legacy
