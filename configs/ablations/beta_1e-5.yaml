# base: ../coirl.yaml
# Beta table: behaviour-cloning weight beta = 1e-5 (LAW is beta = infinity: configs/law.yaml).
model:
  beta: 1.0e-05
