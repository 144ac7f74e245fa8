# SLURM through submitit, one job per sweep value:
#   carx-jax -m hydra/launcher=slurm hydra.launcher.partition=gpu +sweep=NAME
# Needs the Hydra submitit launcher: pip install -e ".[scale]" (or hydra-submitit-launcher).
defaults:
  - submitit_slurm
timeout_min: 120
nodes: 1
tasks_per_node: 1
cpus_per_task: 8
gpus_per_node: 1
mem_gb: 32
partition: null
