# base: ../coirl.yaml
# Beta table: behaviour-cloning weight beta = 5e-4 (LAW is beta = infinity: configs/law.yaml).
model:
  beta: 5.0e-04
