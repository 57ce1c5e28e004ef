# KBR: ConvNeXt-B + DispNet depth, ConvNeXt-T pose with learned intrinsics, all augmentations.
seed: 0
data:
  size: [384, 640]          # base (h, w) for every dataset unless `sizes` overrides it
  sizes: {}                 # per dataset: {kitti: [192, 640]}
  batch_size: 4             # per process
  workers: 4
  n_per_epoch: {slowtv: 30000, cribstv: 15000, mannequin: 15000, kitti: 15000, default: 15000}
  k_max: {driving: 1, cribstv: 3, default: 5}   # support gap k ~ U{1..k_max}: by category, then dataset prefix
  fixed_supp: false         # ablation: always k = 1
  max_retries: 10           # redraws when a support frame is missing
  val_batches: 50
aug:
  flip: 0.5
  jitter: 0.5
  randaug: 0.3
  randaug_ops: 3
  cutout: 0.3
  araug: 0.7
model:
  depth: {encoder: convnext_base, decoder: dispnet, pretrained: true, min_depth: 0.1, max_depth: 100.0}
  pose: {encoder: convnext_tiny, pretrained: true, learn_K: true, fwd_pose: false, pose_scale: 0.01}
loss:
  ssim_alpha: 0.85
  smooth_weight: 0.001      # halved per scale
  automask: true
  min_reproj: true
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-3
  encoder_lr_mult: 1.0      # depth encoder's lr = lr * this
  warmup_steps: 1000
  epochs: 60
  drop_epoch: 40            # lr x drop_gamma from this share of training on
  drop_gamma: 0.1
  grad_clip: null
train:
  max_steps: null
  amp: bf16                 # on CUDA: bf16, fp16 or none; CPU always runs float32
  log_every: 20
  ckpt_every: 1000
