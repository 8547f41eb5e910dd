# @package _global_
# Case study B (docs/reference/case_studies.md); use as +case=B
env:
  case: B
