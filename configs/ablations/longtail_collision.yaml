# base: ../coirl.yaml
# Long-tail collision subset: tokens from 'coirl data longtail --kind collision'.
data:
  token_file: longtail_collision.txt
