# One PID per output (derivative on the measurement, anti-windup by clamping, output clipped
# to the input limits): carx_jax/controllers/pid.py.
# The gains were tuned on the paper's plant, by
#   python -m carx_jax.tune_pid --write
# on 200 episodes of seed 1 (the runs evaluate on seed 0): 2048 random
# gain sets (search seed 0), then a compass search; objective: the mean over episodes
# of the per-episode mean goal NLL summed over the outputs (1.884663 at these gains).
# tune_pid: {"overrides": [], "episodes": 200, "samples": 2048, "seed": 1, "search_seed": 0, "min_step": 0.0625}
controller: pid
settings:
  kp: [0.0926, 0.164]
  ki: [0.00761, 0.273]
  kd: [0.204, 1.66]
