"""The pose net: relative pose and (optionally) the camera intrinsics from a channel-concatenated image pair."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from kbr.train.checks import check_shape
from kbr.train.config import ConfigError, PoseConfig
from kbr.train.geometry import intrinsics_matrix, pose_vec_to_mat
from kbr.train.models.encoders import IMAGENET_MEAN, IMAGENET_STD, timm_encoder
from kbr.train.sections import default_of


def _pose_head(ch: int, cout: int, kind: str = default_of(PoseConfig, "head")) -> nn.Sequential:
    """One output head of the pose net on the squeezed ``ch``-channel map; the caller pools its output.

    ``conv``: the authors' pose/focal/offset decoders (src/networks/pose.py: _get_pose_dec, _get_focal_dec,
    _get_offset_dec): 2 x (3x3 conv + ReLU) at ``ch`` channels, then a 1x1 conv. ``linear``: global average
    pooling, then a 1x1 conv (a linear layer on the pooled feature, SfM-Learner / Monodepth2's light head).
    """
    if kind == "conv":
        return nn.Sequential(nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU(True), nn.Conv2d(ch, ch, 3, padding=1),
                             nn.ReLU(True), nn.Conv2d(ch, cout, 1))
    if kind == "linear":
        return nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(ch, cout, 1))
    raise ConfigError(f"model.pose.head must be 'conv' or 'linear', got {kind!r}")


class PoseNet(nn.Module):
    """Relative pose and (optionally) intrinsics from a channel-concatenated image pair.

    The decoders are the authors' (``src/networks/pose.py``, after SfM-Learner and DiW): the encoder's last map is
    squeezed to 256 channels (1x1 conv + ReLU); the pose head, and with ``learn_K`` a focal and a principal-point
    head, are each 2 x (3x3 conv 256 + ReLU), a 1x1 conv and global average pooling; the pose is scaled by
    ``pose_scale`` (their ``pose_eps = 0.01``), the focal lengths go through softplus and the principal point
    through sigmoid, then both are scaled by the image's W and H. The authors' pose conv has 12 outputs (a pose for
    each of 2 images, a legacy of SfM-Learner that their docstring keeps only for old checkpoints) of which their
    trainer uses the first 6; this one has those 6 (1,542 parameters fewer, the same function).

    ``head="linear"`` replaces each decoder by pooling + one linear layer. Trained from random weights at 64x96
    (the ``tiny`` config) the authors' three-layer heads move the pose so fast under AdamW that the depth net's
    sigmoid saturates within 20-60 steps (every pixel at min or max depth, where no gradient is left; issue 16,
    measured at lr 1e-3 and 2e-4); the linear head does not. ``kbr`` and ``kbr_pp`` keep the authors' heads.

    Args:
        encoder: timm model name (the first conv takes 6 channels).
        pretrained: where the encoder's weights come from (``train.models.weights``); timm adapts the 3-channel
            stem to 6 channels (``adapt_input_conv``).
        learn_K: add the focal-length (softplus) and principal-point (sigmoid) heads.
        pose_scale: multiplies the pose outputs so the initial motion is small.
        head: ``conv`` (the authors') or ``linear`` (see above).
    """

    def __init__(self, encoder: str = "convnext_tiny", pretrained: bool | str = False,
                 learn_K: bool = default_of(PoseConfig, "learn_K"),
                 pose_scale: float = default_of(PoseConfig, "pose_scale"), head: str = default_of(PoseConfig, "head")):
        super().__init__()
        self.encoder = timm_encoder(encoder, pretrained, in_chans=6)
        ch = self.encoder.feature_info.channels()[-1]
        self.squeeze = nn.Sequential(nn.Conv2d(ch, 256, 1), nn.ReLU(True))
        self.pose = _pose_head(256, 6, head)
        self.learn_K = learn_K
        if learn_K:
            self.focal = _pose_head(256, 2, head)
            self.centre = _pose_head(256, 2, head)
        self.pose_scale = pose_scale
        mean = torch.tensor(IMAGENET_MEAN).repeat(2).view(1, 6, 1, 1)  # ImageNet's, as the authors' (see depth.py)
        std = torch.tensor(IMAGENET_STD).repeat(2).view(1, 6, 1, 1)
        self.register_buffer("mean", mean, False)
        self.register_buffer("std", std, False)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Pose mapping points of view ``a`` into view ``b``.

        Args:
            a: (B, 3, H, W) image in [0, 1].
            b: (B, 3, H, W) image in [0, 1].

        Returns:
            (T_ab (B, 4, 4), K (B, 3, 3) in pixels of the current (H, W), or None without learned K).
        """
        check_shape(a, "B 3 H W", "a")
        if a.shape != b.shape:
            raise ValueError(f"a {tuple(a.shape)} and b {tuple(b.shape)} differ")
        H, W = a.shape[-2:]
        x = (torch.cat([a, b], 1) - self.mean) / self.std
        f = self.squeeze(self.encoder(x)[-1])
        v = self.pose_scale * self.pose(f).float().mean((2, 3))
        T = pose_vec_to_mat(v[:, :3], v[:, 3:])
        if not self.learn_K:
            return T, None
        focal = F.softplus(self.focal(f).float().mean((2, 3)))
        centre = torch.sigmoid(self.centre(f).float().mean((2, 3)))
        # Normalised -> pixels of the current size as the authors' resize_K (src/tools/geometry.py: fx = f*W,
        # cx = c*W); -0.5 because pixel centres are integers here (train/geometry.py), so c in [0, 1] spans
        # the image [-0.5, W - 0.5].
        K = intrinsics_matrix(focal[:, 0] * W, focal[:, 1] * H, centre[:, 0] * W - 0.5, centre[:, 1] * H - 0.5)
        return T, K
