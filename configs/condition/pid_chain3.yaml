# One PID per output (derivative on the measurement, anti-windup by clamping, output clipped
# to the input limits): carx_jax/controllers/pid.py.
# The gains were tuned on the plant and goals that the overrides set, by
#   python -m carx_jax.tune_pid --write --preset pid_chain3 'plant.mass=[1.0,1.0,1.0]' 'plant.damping=[0.1,0.1,0.1]' 'plant.stiffness=[1.0,1.0,1.0]' 'plant.init_position=[0.0,0.0,0.0]' 'plant.init_velocity=[0.0,0.0,0.0]' 'agent.goal_mean=[1.0,2.0,3.0]' 'agent.goal_var=[1.0,1.0,1.0]'
# on 200 episodes of seed 1 (the runs evaluate on seed 0): 2048 random
# gain sets (search seed 0), then a compass search; objective: the mean over episodes
# of the per-episode mean goal NLL summed over the outputs (2.901421 at these gains).
# tune_pid: {"overrides": ["plant.mass=[1.0,1.0,1.0]", "plant.damping=[0.1,0.1,0.1]", "plant.stiffness=[1.0,1.0,1.0]", "plant.init_position=[0.0,0.0,0.0]", "plant.init_velocity=[0.0,0.0,0.0]", "agent.goal_mean=[1.0,2.0,3.0]", "agent.goal_var=[1.0,1.0,1.0]"], "episodes": 200, "samples": 2048, "seed": 1, "search_seed": 0, "min_step": 0.0625}
controller: pid
settings:
  kp: [0.01, 0.256, 0.136]
  ki: [0.001, 0.00941, 0.16]
  kd: [0.193, 0.687, 1.06]
