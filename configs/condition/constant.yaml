# A fixed control per input. On the paper's plant u = (0, 1) holds the goal positions
# (1, 2) in the steady state (K z = u): the open-loop answer with the model known.
controller: constant
settings:
  u: [0.0, 1.0]
