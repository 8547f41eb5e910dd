# @package _global_
# Case study A (shared/reference/case_studies.md); use as +case=A
env:
  case: A
