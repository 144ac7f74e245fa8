# Linear MPC with the input limits as hard box constraints, on the same Kalman estimate as lqg and given the
# same exact map (carx_jax/controllers/mpc.py): a QP per step over mpc.horizon steps, the LQR cost-to-go as
# the terminal cost, warm-started from the shifted last plan. Its settings come from the run's `mpc` section
# (mpc.horizon, mpc.q, mpc.r, mpc.process_var, mpc.qp_max_iter, mpc.qp_tol); values here override them.
controller: mpc
