# base: coirl_release.yaml
# The release's run as it ran: 8 GPUs x 1 sample (its samples_per_gpu=1 on 8 A800s), plain DDP,
# float32 with TF32 matmuls and convolutions (torch 1.9's default there) and deterministic
# kernels (its train script passes --deterministic: cuDNN's deterministic algorithms, no
# benchmark). The same 8-sample update as coirl_release.yaml on one device: DDP averages the
# ranks' gradients and every loss is a per-sample mean (docs/distributed.md).
# deterministic true is torch.use_deterministic_algorithms(True): cuDNN and every other op that
# has a deterministic kernel; an op without one raises (none on the CPU; not run on a GPU here:
# --trainer.deterministic warn turns such an error into a warning).
tf32: true
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp
  precision: 32-true
  deterministic: true
data:
  batch_size: 1
