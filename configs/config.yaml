# The paper's experiment (Nisslbeck & Kouw, IWAI 2024, Sec. 4), Monte Carlo over
# seeded episodes. Every key is documented in README.md ("Configuration").
defaults:
  - plant: msd
  - agent: arx_efe
  - _self_
  - experiment: null     # presets in configs/experiment/, e.g. experiment=published_code

seed: 0            # master seed; episode e uses fold_in(key(seed), e)
episodes: 10000    # seeded episodes per condition
steps: 90          # agent steps per episode (T)
dtype: float64     # float64 | float32
conditions: [coupled, uncoupled]   # the CLI runs each on the same noise
mc:
  chunk_size: 1000       # episodes per compiled batch (the last chunk is padded); on a GPU use 100000 or more
  keep_trajectories: 16  # full trajectories kept for the first N episodes; all get per-episode summaries
  progress: auto         # auto (bar on a terminal, log lines otherwise) | bar | log | off
  log_every_s: 10.0      # seconds between progress log lines
  vectorize_sweep: false # run a numeric sweep as one vmapped job (see README, "Sweeps")
  shard: true            # split each chunk over all local JAX devices
  compile_cache: auto    # JAX's persistent compilation cache: auto (~/.cache/carx-jax/xla) | off | a folder
stats:
  settle_tol: 0.1        # settled: |y - goal mean| stays below this to the end
output:
  figures: true          # paper-layout figures
  figure_episode: 0      # which episode the figures show
  figure_format: png     # png | pdf | svg
  trajectories: true     # write trajectories.npz (the kept episodes)
  episode_stats: true    # write episodes.npz (per-episode summaries of every episode)

hydra:
  job:
    name: carx-jax
    chdir: false         # outputs go to hydra.runtime.output_dir; the cwd is left alone
    env_set:
      # several processes on one GPU: do not let each take 75% of its memory
      XLA_PYTHON_CLIENT_PREALLOCATE: "false"
