# probing (goal, information gain and control prior; no variance term) with uncoupled agents.
controller: arx_efe
settings:
  coupled: false
  efe_terms: {goal: true, variance: false, info_gain: true, control_prior: true}
