# Certainty equivalence (the sequels' quadratic-cost regulator, QCR): the same Bayesian ARX agents, uncoupled,
# choosing u by the goal term and the control prior only: the posterior mean used as if it were the truth.
controller: arx_efe
settings:
  coupled: false
  efe_terms: {goal: true, variance: false, info_gain: false, control_prior: true}
