# base: coirl.yaml
# The CPU demo: full CoIRL-AD (both actors, world model, dreaming critic, competition)
# at a small size on the synthetic demo world; trains and tests in minutes on 2 cores.
# Departures from the paper config, each measured on this world (see the commits):
# - wm_state_grad false: the world model is trained by L_wm, but L_wm does not reach the
#   perception through the T-3 tokens. With a randomly initialised small CNN it otherwise
#   collapses the latent tokens to sample-independent values in some seeds (IL actor at
#   the per-command mean, train/il/token_std ~0.01).
# - rl_init_from_il true: the RL actor starts as a copy of the IL actor, so the
#   competition's weight averaging mixes two nearby networks, not two random ones.
# - the competition ranks the actors by position L2 (score l2) on 3 held-out train
#   scenes (holdout_scenes, score_on holdout), not by the reward on the training
#   batches. With 24 train scenes seen ~6 times each, the training-batch score
#   rewards in-sample fit; and the reward's exp(-||p - p_e||) saturates for errors
#   of metres, so it preferred the RL actor even on held-out scenes where the RL
#   actor's L2 was 0.5 m worse, and every merge moved the IL actor away from the data.
# - group_size 8 and a 1-layer world model: the imagination of the dreaming critic
#   (world model on K x G = 6 x G imagined states per sample) was the largest forward
#   cost (0.127 s of a 0.61 s step); 600 iterations, world on disk: 7 min 36 s -> 6 min 35 s,
#   8 min 01 s from an empty data root (single frame), inside the 10 minutes on 2 cores.
# - num_past_frames 1 (the temporal variant, early fusion; model and data): frame T-1
#   (0.5 s earlier) is stacked with frame T on the image channels, so the planner can read
#   the ego's motion from the images (still no ego-status input). The synthetic world gives
#   a single image little to read the speed from. Seeds 0-6, IL actor val L2 avg:
#   3.275 / 3.061 / 3.804 / 3.525 / 3.584 / 3.641 / 3.129 m (single frame: 3.715 / 3.466 /
#   4.041 / 3.638 / 3.678 / 3.285 / 3.142 m; per-command mean 3.733 m); seeds 7-9: 3.474 /
#   3.726 / 3.469 m, so 9 of 10 seeds beat the mean (seed 8 by 0.007 m). Costs ~50 s of
#   the 600 iterations (7 min 30 s with the world on disk, 8 min 55 s from an empty root).
# Not used: model.plan_anchor mean (planning heads as residuals to the per-command mean).
#   Over seeds 0, 1, 3, 5 it beat the mean in 2 of 4 (3.682 / 3.777 / 3.725 / 3.766 m);
#   without it seeds 0-6 beat it in 6 of 7 (both single frame).
# World v2 (56 scenes x 28 keyframes; the road class sets speed, lanes and markings) and the
#   release's frame T-3 supervision, seed 0: IL actor 3.231 m, RL 3.213 m, per-command mean
#   3.234 m, constant velocity 2.293 m: the camera planner did not read the speed.
# - motion ground (world v3, whose ground has a coarse texture): frames T-1 and T compared on
#   the flat ground, camera-only (coirl/model/motion.py). Seeds 0-4, IL actor test L2 avg:
#   1.973 / 2.113 / 2.157 / 1.943 / 2.293 m (constant velocity 2.293, per-command mean 3.234;
#   camera-only with stacked frames it was 3.231 on seed 0);
#   costs ~0.1 s per iteration. Then its window narrowed to the ego's road (x +-6 m, clip 0.3;
#   gross matching errors 7 % -> 0-2 %), the competition exchanges the actors' ego_embed (the
#   motion embedding) with the decoders, and the step got cheaper (sky crop, small_cnn
#   [8, 16, 32, 96], foreach AdamW): seeds 0-4
#   2.000 / 1.962 / 2.052 / 1.849 / 1.916 m (RL actor 2.027 / 1.892 / 1.955 / 1.922 / 1.935).
model:
  backbone: small_cnn
  backbone_weights: null  # random init, offline (the paper configs load ImageNet weights)
  small_cnn_channels: [8, 16, 32, 96]  # half the early widths: the speed comes from model.motion (see the header)
  embed_dims: 64
  num_heads: 4
  ffn_dims: 128
  dropout: 0.0
  queries_per_view: 4
  depth_bins: 8
  lr: 1.0e-03
  backbone_lr_mult: 1.0
  warmup_steps: 50
  group_size: 8
  wm_layers: 1
  wm_state_grad: false
  rl_init_from_il: true
  num_past_frames: 1
  motion: ground  # frames T-1 and T matched on the flat ground (coirl/model/motion.py): the camera's speed reading
data:
  dataroot: data/synth-demo
  version: v1.0-synth
  synthesize: true
  synth_preset: demo
  image_size: [192, 112]
  crop_top: 32  # the sky rows: views of 192 x 80 reach the backbone (lidar2img follows)
  augment: false
  holdout_scenes: 3
  train_slice_scenes: 3  # train_slice/* in TensorBoard: L2 on 3 trained scenes beside val
  num_past_frames: 1
  batch_size: 8
  num_workers: 2
trainer:
  max_epochs: -1
  max_steps: 600
  val_check_interval: 200
  check_val_every_n_epoch: null
  log_every_n_steps: 10
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs
      name: demo
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        every_n_train_steps: 200
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: coirl.callbacks.EMACritic
      init_args:
        decay: 0.9
    - class_path: coirl.callbacks.Competition
      init_args:
        every_n_steps: 100
        min_gap: 1.0
        max_gap: 10.0
        p: 0.5
        score: l2
        score_on: holdout
        gap_scale: 1.0  # thresholds 1 / 10 as measured on the l2 score (about 3.5 would match the release score's scale)
    - class_path: coirl.callbacks.CompetitionDiagnostics
      init_args:
        every_n_steps: 10
test_after_fit: true
