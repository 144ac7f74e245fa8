seed: 0
episodes: 300
steps: ${carx_steps:108,${carx_div:${plant.substeps},100}}
dtype: float64
conditions:
- coupled
- uncoupled
lqg:
  q: 1.0
  r: 0.001
  process_var: 1.0e-06
mpc:
  horizon: 10
  q: 1.0
  r: 0.001
  process_var: 1.0e-06
  qp_iters: 16
mc:
  chunk_size: auto
  keep_trajectories: 16
  progress: auto
  log_every_s: 10.0
  vectorize_sweep: false
  shard: true
  compile_cache: auto
stats:
  settle_tol: 0.1
  reference: null
output:
  figures: false
  figure_episode: 0
  figure_format: png
  trajectories: true
  episode_stats: true
plant:
  name: msd_chain
  integrator: verlet
  mass:
  - 1.0
  - 1.0
  damping:
  - 0.1
  - 0.1
  stiffness:
  - 1.0
  - 1.0
  init_position:
  - 0.0
  - 0.0
  init_velocity:
  - 0.0
  - 0.0
  dt: 0.01
  substeps: 240
  u_min: -1.0
  u_max: 1.0
  obs_noise_var: 1.0e-05
  process_noise_var: 0.0
  actuated: []
agent:
  coupled: true
  coupling: full
  efe_form: paper
  memory_y: 2
  memory_u: 2
  memory_other_y: 2
  memory_other_u: 0
  alpha0: 2.0
  beta0: 3.0
  lambda0: 1.0
  eta: 0.001
  goal_mean:
  - 1.0
  - 2.0
  goal_var:
  - 1.0
  - 1.0
  n_grid: 999
  grid_search: stationary
  optimizer: newton
  horizon: 3
  opt:
    steps: null
    restarts: 6
    method: adam
    learning_rate: 0.05
    constraint: project
    barrier:
    - 0.01
    - 1.0e-10
    line_search: 10
    race:
    - 0
    - 0
  nested:
    solver: jacobi
    iters: 3
    restarts: null
    steps: null
  efe_terms:
    goal: true
    variance: true
    info_gain: true
    control_prior: true
