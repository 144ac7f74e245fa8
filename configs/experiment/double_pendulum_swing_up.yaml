# @package _global_
# A swing-up attempt: both links upright (theta = (pi, pi)) from hanging at rest, both motors. The static
# torques upright are 0, but the +-15 N m limits cannot lift link 1 straight up (that needs mu1 = 14.7 N m
# at theta1 = pi/2 plus what link 2 adds): a swing-up must pump energy (results/double_pendulum/swing_up/).
defaults:
  - double_pendulum
steps: 300
agent:
  goal_mean: [3.141592653589793, 3.141592653589793]
