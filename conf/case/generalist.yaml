# @package _global_
# The generalist (issue 28): one policy for any structured sector and density. The training pool of generated
# sectors (seeds 0..63; never the benchmark's held-out seeds >= 100000), each episode's traffic drawn from 1x
# to 3x, and the observation that means the same on every sector (env.features=relative, envs/relative.py).
# Use as +case=generalist: the same as +case=generated env.traffic=[1,3] env.features=relative.
env:
  case: generated
  traffic: [1, 3]
  features: relative
