# @package _global_
# What the 999-point control grid costs (issue 10): the paper's agents choosing on the grid (`coupled`,
# `uncoupled`: the default, the exact grid argmin) beside the same agents choosing the exact continuous
# minimiser of the one-step EFE on [u_min, u_max] (agent.optimizer exact), on the same seeds, all paired
# against coupled (results/quantisation/):
#   carx-jax experiment=quantisation hydra.run.dir=results/quantisation
conditions:
  - coupled
  - uncoupled
  - {preset: coupled, name: coupled_exact, settings: {optimizer: exact}}
  - {preset: uncoupled, name: uncoupled_exact, settings: {optimizer: exact}}
