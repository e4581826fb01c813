# base: coirl.yaml
# CoIRL-AD on 8 GPUs with DDP, bf16 mixed precision (paper: 8 GPUs, batch 1 per GPU).
# Multi-node: add --trainer.num_nodes N and launch with torchrun or SLURM (see README).
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp_find_unused_parameters_true  # the IL actor's sigma head and, with mask none, the waypoint attention get no gradient; interval/two-stage steps touch subsets
  precision: bf16-mixed
  sync_batchnorm: false
