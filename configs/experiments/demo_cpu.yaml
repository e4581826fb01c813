# base: ../pieces/demo_size.yaml
# Overlay for the experiment plans on 2 CPU cores: every row gets the demo's size and budget
# (pieces/demo_size.yaml) and keeps its own strategy, losses and competition; a validation
# every 120 iterations, so that the last 20 % of a run shows whether it has converged, and the
# held-out scores after each exchange.
model:
  log_figures: false
trainer:
  val_check_interval: 120
competition:
  measure_exchange: true  # held-out scoring: the scores after each exchange, for the report
