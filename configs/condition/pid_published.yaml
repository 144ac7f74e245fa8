# One PID per output (derivative on the measurement, anti-windup by clamping, output clipped
# to the input limits): carx_jax/controllers/pid.py.
# The gains were tuned on the plant and goals that the overrides set, by
#   python -m carx_jax.tune_pid --write --preset pid_published experiment=published_code
# on 200 episodes of seed 1 (the runs evaluate on seed 0): 2048 random
# gain sets (search seed 0), then a compass search; objective: the mean over episodes
# of the per-episode mean goal NLL summed over the outputs (1.892644 at these gains).
# tune_pid: {"overrides": ["experiment=published_code"], "episodes": 200, "samples": 2048, "seed": 1, "search_seed": 0, "min_step": 0.0625}
controller: pid
settings:
  kp: [0.01, 0.0397]
  ki: [0.001, 0.106]
  kd: [0.135, 0.462]
