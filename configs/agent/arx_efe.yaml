# ARX-EFE agent, one per mass; coupled: true is CARX-EFE.
coupled: true
efe_form: paper          # paper | legacy (published code: 2x J, same control prior)
memory_y: 2              # own past outputs
memory_u: 2              # controls, counting the current one
memory_other_y: 2        # other agents' past outputs (coupled only)
alpha0: 2.0
beta0: 3.0
lambda0: 1.0             # prior precision Lambda0 = lambda0 * I (mu0 = 0)
eta: 1.0e-3              # control prior precision
goal_mean: [1.0, 2.0]
goal_var: [1.0, 1.0]
n_grid: 999              # control grid points on [u_min, u_max]
grid_search: stationary  # stationary: score only the ends and the cells around J's stationary points | full: every point (same choice, tested)
efe_terms:
  goal: true             # (m - m*)^2 / (2 v*)
  variance: true         # beta/(alpha-1) (x'L^-1x + 1) / (2 v*)
  info_gain: true        # -1/2 ln(x'L^-1x + 1)
  control_prior: true    # eta/2 u^2
