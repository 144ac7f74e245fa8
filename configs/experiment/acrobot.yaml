# @package _global_
# The acrobot (elbow motor only, plant=acrobot) on the double pendulum's task: the offset pose
# theta = (0.5, 0.5) rad from hanging at rest. The shoulder's agent is passive (it learns and predicts
# theta1, never acts); with the one-step EFE the elbow's agent pursues only its own goal (results/acrobot/).
defaults:
  - double_pendulum
  - override /plant: acrobot
