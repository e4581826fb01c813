# base: ../coirl.yaml
# Appendix A: naive group sampling (all steps sampled at once) instead of step-aware.
model:
  sampling: naive
