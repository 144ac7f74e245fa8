"""Hydra multirun sweeps (the config group ``sweep``): ``carx-jax -m +sweep=NAME``."""
