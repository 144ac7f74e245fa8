# Linear MPC with the input limits as hard box constraints, on the same Kalman estimate as lqg and given the
# same exact map (carx_jax/controllers/mpc.py): a QP per step over mpc.horizon steps, the LQR cost-to-go as
# the terminal cost, solved exactly each step by a dual active-set method (no warm start needed). Its
# settings come from the run's `mpc` section (mpc.horizon, mpc.q, mpc.r, mpc.process_var, mpc.qp_iters); values here override them.
controller: mpc
