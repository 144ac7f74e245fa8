# @package _global_
# The baselines under the authors' published code (its plant update and EFE scaling, see
# experiment=published_code), on the same seeds (results/baselines/).
defaults:
  - baselines
  - published_code
