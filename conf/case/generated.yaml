# @package _global_
# Generated sectors (docs/environment.md, "Generated sectors, merges and diverges"): one of the training pool's
# 64 sectors (seeds 0..63) drawn per episode, as case D draws one of A, B, C; use as +case=generated.
# Seeds >= 100000 are the benchmark's held-out sectors: never train on them.
env:
  case: generated
