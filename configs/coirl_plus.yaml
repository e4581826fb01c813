# base: coirl.yaml
# CoIRL-AD+ (issue 31): the "combination" row of docs/results.md at the paper's size, the
# configuration whose RL lowered the deployed actor's open-loop collision rate against LAW on
# every seed of that plan's test world (docs/results.md; 3 seeds, so not significant after the
# plan's correction). On top of coirl.yaml: both actors unmasked, the acting competition exchanging
# the whole decision path (view queries and decoders, position encoder, waypoint decoder, planning
# head, plus the waypoint attention and the sigma head), and imitation measured on displacements in
# the reward. G = 32 is coirl.yaml's (the paper's). The competition keeps coirl.yaml's score (the
# release's, on training batches): the demo's held-out L2 score is a small-world setting
# (demo_plus.yaml has it, as the measured row did).
causal_mask:
  il: none
  rl: none
competition:
  exchange: decision_path
model:
  reward:
    imitation_on: displacement
trainer:
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: coirl_plus
