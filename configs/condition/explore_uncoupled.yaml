# Pure exploration: the same Bayesian ARX agents, uncoupled, choosing u by the information gain and
# the control prior only (no goal): how much the epistemic term alone moves the plant.
controller: arx_efe
settings:
  coupled: false
  efe_terms: {goal: false, variance: false, info_gain: true, control_prior: true}
