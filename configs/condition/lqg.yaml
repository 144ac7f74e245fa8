# The known-model ceiling: LQR on a steady-state Kalman estimate, given the plant's exact map over one
# agent step and its initial state (carx_jax/controllers/lqg.py). Its weights and the filter's process
# noise come from the run's `lqg` section (lqg.q, lqg.r, lqg.process_var); values here override them.
controller: lqg
