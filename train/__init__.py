"""kbr.train: KBR-style self-supervised depth training from curated Parquet indexes.

Modules: ``data`` (targets + supports, mixing), ``augment`` (photometric ops, AR-Aug), ``geometry`` (poses,
intrinsics, warping), ``losses``, ``models`` (timm encoders, DispNet/DPT, pose + intrinsics), ``trainer``
(loop, DDP, checkpoints), ``export`` (checkpoint loader for ``eval``), ``cli`` (``kbr train``). Nothing heavy is
imported here.
"""
