# Ablation: intrinsics from the index (no learned K); every frame needs fx, fy, cx, cy.
base: kbr
model:
  pose: {learn_K: false}
