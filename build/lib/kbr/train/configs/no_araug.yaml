# Ablation: no aspect-ratio augmentation.
base: kbr
aug:
  araug: 0.0
