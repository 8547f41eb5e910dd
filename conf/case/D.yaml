# @package _global_
# Case study D (docs/reference/case_studies.md); use as +case=D
env:
  case: D
