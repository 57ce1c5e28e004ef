"""Fixtures for the eval tests: small synthetic scenes with exact depth and a tiny TorchScript model."""

from __future__ import annotations

import warnings

import pytest
from PIL import Image

from kbr.eval.synth.planes import render_scene


@pytest.fixture(scope="session")
def scene():
    """(images (4, 48, 96, 3) uint8, depth (4, 48, 96) float32 exact, K (4, 4, 4))."""
    return render_scene(4, (48, 96), seed=3)


@pytest.fixture(scope="session")
def scene_dir(scene, tmp_path_factory):
    """The scene's images written as PNGs: (folder, [paths])."""
    folder = tmp_path_factory.mktemp("scene")
    paths = []
    for i, img in enumerate(scene[0]):
        paths.append(folder / f"{i:05d}.png")
        Image.fromarray(img).save(paths[-1])
    return folder, paths


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """A tiny TorchScript depth model: a 3x3 conv + softplus, (B, 3, H, W) -> (B, 1, H, W) disparity."""
    torch = pytest.importorskip("torch")

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 1, 3, padding=1)
            torch.nn.init.constant_(self.conv.weight, 0.05)
            torch.nn.init.constant_(self.conv.bias, 0.1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            rows = torch.linspace(0.0, 1.0, x.shape[2], dtype=x.dtype).view(1, 1, -1, 1)
            return torch.nn.functional.softplus(self.conv(x)) * (0.1 + rows)

    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    with warnings.catch_warnings():  # TorchScript is deprecated in recent torch, still loadable everywhere
        warnings.simplefilter("ignore", FutureWarning)
        torch.jit.save(torch.jit.script(Tiny()), str(path))
    return path

