# @package _global_
# Reproduce the authors' published code (docs/model.md, "Paper vs published code"):
# its plant update puts the control into the velocity twice, and its EFE is twice
# the paper's J with the same control prior.
plant:
  integrator: legacy
agent:
  efe_form: legacy
