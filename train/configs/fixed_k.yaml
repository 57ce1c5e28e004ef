# Ablation: intrinsics from the index (no learned K); each target needs its video's first frame's K (data.video_K).
base: kbr
model:
  pose: {learn_K: false}
