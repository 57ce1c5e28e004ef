# KBR: ConvNeXt-B + DispNet depth, ConvNeXt-T pose with learned intrinsics, all augmentations.
seed: 0
data:
  size: [384, 640]          # network (h, w): validation, and batches AR-Aug leaves at the network size
  sizes: {kitti: [192, 640], mannequin: [384, 640], slowtv: [384, 640]}   # the authors' val shapes, by name/prefix
  batch_size: 4             # per process
  workers: 4
  n_per_epoch: {slowtv: 30000, cribstv: 15000, mannequin: 15000, kitti: 15000, default: 15000}
  k_max: {driving: 1, kitti: 1, cribstv: 3, mannequin: 5, default: 5}   # k ~ U{1..k_max}: by category, then name
  fixed_supp: false         # ablation: always k = 1
  max_retries: 10           # redraws when a support frame is missing
  val_batches: 50           # x batch_size val targets per dataset, spread over every video (seed val_seed)
  val_seed: 0
  jpeg_draft: true          # decode JPEGs at 1/2, 1/4, 1/8 scale when the final resize allows it
  mix: round_robin          # one batch of each dataset in turn, items drawn with replacement (ConcatDataLoader)
  order: [kitti, mannequin, slowtv, cribstv]   # the authors' config order (cfg/kbr/default.yaml); CribsTV: last
  test_supports: true       # a benchmark's test frame may be a support, never a target (src/datasets/kitti_raw_lmdb.py)
  video_K: first            # one K per video, its first frame's (api/data/lmdb/mannequin.py); frame: each its own
aug:
  flip: 0.5
  jitter: 0.5
  randaug: 0.0             # KBR has no RandAugment or CutOut (they are KBR++'s: kbr_pp.yaml)
  randaug_ops: 3
  randaug_policy: kbr       # 3 of 7 ops each once, magnitude U(-1,1); authors: monodepth_benchmark's (9 ops, bin 9/31)
  cutout: 0.0
  araug: 0.7
  araug_scale: [0.5, 1.0]   # crop_min, crop_max (src/core/aspect_ratio.py), of the stored frame's sides
  araug_ref: [384, 640]     # aspect_ratio_ref_shape (cfg/kbr/default.yaml): crops get <= araug_eps x its pixels
  araug_eps: 0.8
  araug_skip: ref           # uncropped batches: ref (authors: 720x1280 -> 352x640) or size (data.size/sizes)
  photometric_on: auto      # jitter/RandAugment/CutOut: per batch on the GPU (auto on CUDA), or "loader" (workers)
model:
  # The authors' ImageNet-1k weights: their timm 0.6.12 (docker/environment.yml) loads fb_in1k for convnext_base
  # and convnext_tiny; timm 1.x's default would be fb_in22k_ft_in1k. pretrained: true, a tag, a file or a folder.
  depth: {encoder: convnext_base, decoder: dispnet, pretrained: convnext_base.fb_in1k, min_depth: 0.1, max_depth: 100.0}
  pose: {encoder: convnext_tiny, pretrained: convnext_tiny.fb_in1k, learn_K: true, fwd_pose: false, pose_scale: 0.01,
         head: conv}
loss:
  ssim_alpha: 0.85
  smooth_weight: 0.001      # halved per scale
  automask: true
  min_reproj: true
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-3
  encoder_lr_mult: 1.0      # depth encoder's lr = lr * this
  warmup_steps: 0           # (step warm-up; off: the epoch warm-up below is the authors')
  warmup_epochs: 4          # LinearLR start_factor 0.1, total_iters 4 epochs (cfg/kbr/default.yaml)
  warmup_start: 0.1
  no_decay_norm_bias: true  # timm create_optimizer_v2 on the whole module (src/tools/parsers.py get_opt)
  epochs: 60                # the schedule's length; --max-steps only stops a run early
  total_steps: null         # or the schedule's length in optimizer steps (over epochs)
  drop_epoch: 40            # lr x drop_gamma from this share of training on
  drop_gamma: 0.1
  grad_clip: null
  accumulate: 2             # Lightning accumulate_grad_batches 2: effective batch 8 (cfg/kbr/default.yaml)
train:
  max_steps: null
  amp: none                 # fp32 as the authors ("16 is causing NaNs"); on CUDA bf16 or fp16 are options
  log_every: 20
  ckpt_every: 1000
  tensorboard: true         # RUN/tb: scalars every log_every steps, an image panel every tb_images_every
  tb_images_every: 500
  matmul: high              # TF32 matmuls on CUDA, as the authors' trainer (matmul: 'high'); highest: true fp32
  cudnn_benchmark: true     # the authors' benchmark: True
