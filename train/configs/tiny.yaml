# CPU smoke runs and the learning check: small encoders, 64x96 images, short schedule.
base: kbr
data:
  size: [64, 96]
  batch_size: 8
  workers: 2
  sizes: {}                 # 64x96 for every dataset (a config's per-dataset table replaces its base's whole)
  n_per_epoch: {default: 400}   # 400 samples (50 steps) an epoch for every dataset, whatever its name
  val_batches: 4
  mix: shuffle              # the measured tiny runs mix shuffled batches, drawn without replacement (kbr: round_robin)
aug:
  araug: 0.0                # no AR-Aug: in 300 CPU steps it only slows learning (docs/experiments/2026-12-tiny-and-the-slow-room.md; kbr keeps it)
  araug_ref: null           # with aug.araug > 0, the AR-Aug reference is each dataset's network size
  randaug: 0.0              # kbr's augmentations: flips and colour jitter, no RandAugment / CutOut (the `tiny`
  cutout: 0.0               # record: over three seeds they learned both rendered scenes more evenly)
model:
  depth: {encoder: resnet10t, pretrained: false}
  pose: {encoder: resnet10t, pretrained: false, head: linear}   # not the authors' conv heads: the `tiny` record
optim:
  lr: 3.0e-4                # 1e-3 learned the corridor less (the `tiny` record)
  warmup_steps: 20
  warmup_epochs: 0          # a step warm-up, not kbr's epoch one
  accumulate: 1             # one batch per step: --max-steps N is N batches (kbr accumulates 2)
  no_decay_norm_bias: false
  epochs: 6
  drop_epoch: 4
train:
  log_every: 10
  ckpt_every: 100
  tb_images_every: 100
