# @package _global_
# Case study D (shared/reference/case_studies.md); use as +case=D
env:
  case: D
