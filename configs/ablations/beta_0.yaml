# base: ../coirl.yaml
# Beta table: behaviour-cloning weight beta = 0 (LAW is beta = infinity: configs/law.yaml).
model:
  beta: 0.0e+00
