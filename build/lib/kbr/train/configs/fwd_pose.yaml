# Ablation: the forward-motion constraint (pair reversed for negative offsets, pose inverted).
base: kbr
model:
  pose: {fwd_pose: true}
