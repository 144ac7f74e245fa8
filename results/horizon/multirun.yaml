hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: results/horizon
    subdir: ${hydra.job.num}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      agent.horizon: 1,2,3,5,10
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    carx_jax_sweep_failures:
      _target_: carx_jax.cli.SweepFailures
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.sweep.dir=results/horizon
    - +hydra.callbacks.carx_jax_sweep_failures._target_=carx_jax.cli.SweepFailures
    - hydra.mode=MULTIRUN
    task:
    - +sweep=horizon
    - episodes=1000
    - agent.horizon=1,2,3,5
  job:
    name: carx-jax
    chdir: false
    override_dirname: +sweep=horizon,agent.horizon=1,2,3,5,episodes=1000
    id: ???
    num: ???
    config_name: config
    env_set:
      XLA_PYTHON_CLIENT_PREALLOCATE: 'false'
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/configs
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      sweep: horizon
      experiment: null
      agent: arx_efe
      plant: msd
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
seed: 0
episodes: 1000
steps: 90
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
  substeps: 120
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
  horizon: 1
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
