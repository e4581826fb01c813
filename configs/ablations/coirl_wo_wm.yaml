# base: ../coirl.yaml
# Main table: CoIRL-AD w/o wm (naive PGGS: z-scored immediate returns, no imagination, no critic target).
model:
  rl_method: pggs
