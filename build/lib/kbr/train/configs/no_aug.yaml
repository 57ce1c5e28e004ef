# Ablation: no augmentation at all.
base: kbr
aug: {flip: 0.0, jitter: 0.0, randaug: 0.0, cutout: 0.0, araug: 0.0}
