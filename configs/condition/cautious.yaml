# Cautious control: the same Bayesian ARX agents (coupled) with the goal term, the predictive
# variance (caution) and the control prior, but no information gain (no deliberate exploration).
controller: arx_efe
settings:
  coupled: true
  efe_terms: {goal: true, variance: true, info_gain: false, control_prior: true}
