# Ablation: fixed +-1 support frames (no support-gap randomisation).
base: kbr
data:
  fixed_supp: true
