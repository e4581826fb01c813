# base: no_competition.yaml
# RL-methods table: CQL-style pure offline RL, one RL actor, dataset transitions only (no world model imagination).
model:
  strategy: pure_rl
  deploy_actor: rl
  rl_method: cql
