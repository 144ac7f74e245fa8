# @package _global_
# The double pendulum (carx_jax/plants/double_pendulum.py) held at the offset pose theta = (0.5, 0.5) rad
# from hanging at rest: the static torques there are (9.41, 2.35) N m, inside the limits of +-15 N m.
# Both motors act (plant=double_pendulum); the agents learn ARX models of a nonlinear plant.
# Measured (10 000 episodes, seed 0): median final errors (0.62, 0.20) rad coupled, (0.42, 0.12) uncoupled;
# 8% of the coupled episodes (4.5% uncoupled) end more than pi away (swung over the top), so the means are large.
defaults:
  - override /plant: double_pendulum
steps: 200
conditions: [coupled, uncoupled, shared_controls, zero]
agent:
  goal_mean: [0.5, 0.5]
  goal_var: [1.0, 1.0]
