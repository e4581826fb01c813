# The paper's competition every 50 iterations (short CPU runs). The thresholds are sums over k
# iterations: gap_scale 0.5 = 50 / 100 keeps the per-sample meaning of the paper's 1 / 10
# (calibrated for k = 100).
competition:
  every_n_steps: 50
  gap_scale: 0.5
