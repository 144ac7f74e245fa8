# The paper's experiment (Nisslbeck & Kouw, IWAI 2024, Sec. 4), Monte Carlo over seeded
# episodes. The defaults come from the dataclasses of carx_jax.config (registered with
# Hydra's ConfigStore as `carx_base`, `plant/msd` and `agent/arx_efe`); every key is
# documented in docs/configuration.md, and `carx-jax --cfg job` prints them all.
defaults:
  - carx_base
  - plant: msd
  - agent: arx_efe
  - _self_
  - experiment: null     # presets in configs/experiment/, e.g. experiment=published_code

hydra:
  job:
    name: carx-jax
    chdir: false         # outputs go to hydra.runtime.output_dir; the cwd is left alone
    env_set:
      # several processes on one GPU: do not let each take 75% of its memory
      XLA_PYTHON_CLIENT_PREALLOCATE: "false"
