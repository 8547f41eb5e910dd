# @package _global_
# Case study B (shared/reference/case_studies.md); use as +case=B
env:
  case: B
