# @package _global_
# The acrobot (elbow motor only) on the offset pose theta = (0.5, 0.5) rad, with the agents planning three
# steps ahead: `planning` (each agent its own horizon-3 EFE, Jacobi) and `team` (one joint minimisation of
# both agents' summed EFE, so the elbow's agent also pursues the passive shoulder agent's goal), beside the
# one-step `coupled` agents and `zero`. results/acrobot_team/:
#   carx-jax experiment=acrobot_team hydra.run.dir=results/acrobot_team
defaults:
  - acrobot
conditions: [coupled, planning, team, zero]
