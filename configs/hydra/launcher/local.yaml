# Several local processes, one job each: carx-jax -m hydra/launcher=local +sweep=NAME
# Needs the Hydra joblib launcher: pip install -e ".[scale]" (or hydra-joblib-launcher).
defaults:
  - joblib
n_jobs: 2
