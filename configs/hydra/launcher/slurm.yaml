# SLURM through submitit, one job per sweep value (docs/scale-out.md):
#   carx-jax -m hydra/launcher=slurm hydra.launcher.partition=gpu +sweep=NAME
# Needs the Hydra submitit launcher: pip install -e ".[scale]" (or hydra-submitit-launcher).
# Each key below becomes an sbatch option; set any of them on the command line,
# e.g. hydra.launcher.timeout_min=30, or null to leave the option out.
# The defaults ask for a GPU node: on a CPU-only partition use hydra.launcher.gpus_per_node=null
# (sbatch rejects --gpus-per-node=1 where no node has a GPU), and mem_gb must fit a node.
defaults:
  - submitit_slurm
timeout_min: 120      # --time, minutes
nodes: 1              # --nodes; keep 1: a carx-jax job is one process
tasks_per_node: 1     # --ntasks-per-node; keep 1: srun starts the job once per task
cpus_per_task: 8      # --cpus-per-task
gpus_per_node: 1      # --gpus-per-node; one job per GPU
mem_gb: 32            # --mem, in GB
partition: null       # --partition; null: the cluster's default partition
