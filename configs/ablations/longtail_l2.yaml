# base: ../coirl.yaml
# Long-tail L2 subset: test on tokens from 'coirl data longtail --kind l2' (run both models' 'coirl test' first).
data:
  token_file: longtail_l2.txt
