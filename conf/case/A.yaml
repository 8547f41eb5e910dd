# @package _global_
# Case study A (docs/reference/case_studies.md); use as +case=A
env:
  case: A
