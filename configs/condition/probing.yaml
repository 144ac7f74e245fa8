# Goal and probing without caution: the same Bayesian ARX agents (coupled) choosing u by the goal term,
# the information gain and the control prior, with the predictive-variance term left out. Beside
# coupled (the full EFE) it isolates what the variance term contributes.
controller: arx_efe
settings:
  coupled: true
  efe_terms: {goal: true, variance: false, info_gain: true, control_prior: true}
