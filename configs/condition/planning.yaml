# CARX-EFE planning three steps ahead: each coupled agent minimises its own horizon-H EFE (projected
# Newton, H = 3), the agents settling each other's plans by Jacobi iterations (agent.nested). Beside
# `team`, it separates what the longer horizon buys from what the joint objective buys.
controller: arx_efe
settings:
  coupled: true
  horizon: 3
  optimizer: newton
