# KBR++: DPT decoder on a BEiT-L encoder (lower encoder learning rate), all augmentations.
base: kbr
model:
  # DPT on BEiT-L read at blocks 5, 11, 17, 23; built at its weights' 384x384 (img_size null) with the
  # relative-position tables interpolated to each input's token grid, as the authors' quickstart beit.py, which
  # builds timm's beit_large_patch16_384 for its DPT 'beitl16_384'; the one tag timm has is in22k_ft_in22k_in1k.
  depth: {encoder: beit_large_patch16_384, decoder: dpt, img_size: null,
          pretrained: beit_large_patch16_384.in22k_ft_in22k_in1k}
aug:
  flip: 0.3                 # KBR++: flips and colour jitter "each with 30%" (the paper; cfg/default.yaml: 0.3)
  jitter: 0.3
  randaug: 0.3              # KBR++ adds RandAugment (3 of 7 photometric ops, each once) and CutOut (a fill drawn
  cutout: 0.3               # each iteration): the paper; no public code (docs/training.md)
optim:
  encoder_lr_mult: 0.1      # KBR++: encoder LR x0.1 (backbone_lr in the authors' get_opt)
  no_decay_norm_bias: false # with a backbone LR the authors pass parameter groups: timm then decays every parameter
