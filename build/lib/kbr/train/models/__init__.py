"""Depth and pose networks: timm encoders, a DispNet (Monodepth2-style) or DPT decoder, learned intrinsics.

- ``encoders``: checking a timm name before anything is built, building a feature pyramid;
- ``depth``: ``DepthNet`` with the DispNet decoder, ``disp_to_depth`` / ``depth_to_disp``;
- ``dpt``: DPT with the ViT/BEiT encoder (KBR++);
- ``pose``: ``PoseNet`` (pose and intrinsics heads);
- ``factory``: ``create_*`` by arguments, ``build_*`` from a config section, parameter counts.
"""
