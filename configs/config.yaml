# The paper's experiment (Nisslbeck & Kouw, IWAI 2024, Sec. 4), Monte Carlo over
# seeded episodes. Every key is documented in README.md ("Configuration").
defaults:
  - plant: msd
  - agent: arx_efe
  - _self_
  - experiment: null     # presets in configs/experiment/, e.g. experiment=published_code

seed: 0            # master seed; episode e uses fold_in(key(seed), e)
episodes: 1000     # seeded episodes per condition
steps: 90          # agent steps per episode (T)
dtype: float64     # float64 | float32
conditions: [coupled, uncoupled]   # the CLI runs each on the same noise
output:
  figures: true          # paper-layout figures
  figure_episode: 0      # which episode the figures show
  figure_format: png     # png | pdf | svg
  trajectories: true     # write trajectories.npz

hydra:
  job:
    name: carx-jax
    chdir: false         # outputs go to hydra.runtime.output_dir; the cwd is left alone
