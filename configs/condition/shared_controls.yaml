# CARX-EFE that also shares control memories: each agent's regressor holds the other agents' past outputs
# and their last two controls (agent.memory_other_u; when choosing, an agent assumes the others hold their
# last control). On the double pendulum the elbow motor also turns link 1, so the shoulder's agent needs u2.
controller: arx_efe
settings:
  coupled: true
  memory_other_u: 2
