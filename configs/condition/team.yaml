# Coupled agents planning together: one joint minimisation of the sum of every agent's horizon-H EFE over
# all agents' plans (agent.nested.solver team; projected Newton, H = 3). A passive agent (no motor) plans
# nothing, but its goal enters the sum, so an actuated agent also pursues the passive agent's goal.
controller: arx_efe
settings:
  coupled: true
  horizon: 3
  optimizer: newton
  nested: {solver: team}
