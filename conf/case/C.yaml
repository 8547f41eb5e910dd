# @package _global_
# Case study C (docs/reference/case_studies.md); use as +case=C
env:
  case: C
