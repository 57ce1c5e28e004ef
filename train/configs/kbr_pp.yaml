# KBR++: DPT decoder on a BEiT-L encoder (lower encoder learning rate), all augmentations.
base: kbr
model:
  depth: {encoder: beit_large_patch16_384, decoder: dpt, img_size: [384, 640]}
optim:
  encoder_lr_mult: 0.1
