"""Hydra configs shipped with carx-jax (this folder is the package ``carx_jax.configs``)."""
