"""kbr.train: KBR-style self-supervised depth training from curated Parquet indexes.

Modules: ``config`` (YAML configs and their typed sections), ``data`` (targets + supports, mixing), ``augment``
(photometric ops, AR-Aug), ``checks`` (tensor shape checks), ``geometry`` (poses, intrinsics, warping),
``losses``, ``models`` (timm encoders, DispNet/DPT, pose + intrinsics, ``build_depth_net``), ``objective`` (the
loss, ``KBRModel``), ``trainer`` (loop, checkpoints), ``distributed`` (torchrun, DDP, collectives), ``export``
(checkpoint detector and loader, which ``eval`` registers), ``cli`` (``kbr train``). ``train`` imports nothing of
this repository but ``curate.index`` and itself. Nothing heavy is imported here.
"""
