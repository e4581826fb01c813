# base: coirl.yaml
# CoIRL-AD on 8 GPUs with DDP, bf16 mixed precision (paper: 8 GPUs, batch 1 per GPU).
# Multi-node: add --trainer.num_nodes N and launch with torchrun or SLURM (see README).
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp  # plain DDP: every built parameter gets a gradient; steps that train a subset (interval, two-stage) touch the idle ones with a zero-weighted term (CoIRLModule.touch_idle_parameters)
  precision: bf16-mixed
  sync_batchnorm: false
