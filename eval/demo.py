"""A self-contained evaluation demo with exact ground truth: ``python -m kbr.eval.demo OUT [--index FRAMES]``.

It renders frames of a textured scene made of planes (``eval.synth.planes``: a ground plane, a back wall and a
fronto-parallel board) seen by a pinhole camera with known K, so every pixel's depth is exact. Then:

1. writes the images and a targets NPZ (``OUT/targets/demo.npz``);
2. predicts with a tiny TorchScript model (``row_prior``: disparity grows linearly below the horizon, the
   classic ground-plane prior) through ``kbr eval predict``'s code path, with visualisations;
3. adds a fixed synthetic prediction (``noisy_depth``: the true disparity times a smooth error field, two
   seeds) to show seeds -> mean +- std, drawn beside the ground truth and its error (``eval.panel``,
   ``OUT/viz/noisy_depth``);
4. scores both (least squares) and writes the table (``OUT/tables/table.{md,tex,csv,png}``).

``--index`` (a curated ``frames.parquet``) also runs the TorchScript model on the held-out (``split == val``)
frames and writes their visualisations: those clips have no depth, so they are shown, not scored.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from kbr.eval.synth.planes import HORIZON, render_scene


def save_scripted(module, path: Path) -> Path:
    """TorchScript ``module`` and save it to ``path`` (folders made): a model file any loader of ours reads."""
    import warnings

    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # TorchScript is deprecated in recent torch, still the portable format
        warnings.simplefilter("ignore", FutureWarning)
        torch.jit.save(torch.jit.script(module), str(path))
    return path


def build_row_prior(path: Path, horizon: float = HORIZON) -> Path:
    """Script and save the ``row_prior`` model: (B, 3, H, W) in [0, 1] -> (B, 1, H, W) disparity."""
    import torch

    class RowPrior(torch.nn.Module):
        def __init__(self, horizon: float):
            super().__init__()
            self.horizon = horizon

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            b, _, h, w = x.shape
            rows = torch.linspace(0.0, 1.0, h, device=x.device, dtype=x.dtype)
            disp = torch.clamp(rows - self.horizon, min=0.0) + 0.02
            return disp.view(1, 1, h, 1).expand(b, 1, h, w).contiguous()

    return save_scripted(RowPrior(horizon), path)


def noisy_prediction(depth: np.ndarray, seed: int, amplitude: float = 0.15) -> np.ndarray:
    """A fixed synthetic prediction: ``(1 / depth) * (1 + smooth error)``, scaled by an arbitrary factor.

    Args:
        depth: (N, H, W) true depth.
        seed: error-field seed.
        amplitude: error magnitude.

    Returns:
        (N, H, W) float32 scaled disparity.
    """
    rng = np.random.default_rng(seed)
    n, h, w = depth.shape
    v, u = np.indices((h, w), dtype=np.float64)
    out = np.empty_like(depth)
    for i in range(n):
        fu, fv, ph = rng.uniform(1, 3), rng.uniform(1, 3), rng.uniform(0, 2 * np.pi, 2)
        err = amplitude * np.sin(2 * np.pi * fu * u / w + ph[0]) * np.cos(2 * np.pi * fv * v / h + ph[1])
        out[i] = 0.37 / depth[i] * (1 + err)
    return out.astype(np.float32)


def held_out_rows(index: Path) -> list[dict]:
    """The ``split == val`` rows of a curated ``frames.parquet``, in order.

    Each is ``{"path": absolute path, "frame": source frame number, or None in an index without that column}``.
    """
    import pyarrow.parquet as pq

    names = pq.read_schema(index).names
    rows = pq.read_table(index, columns=[c for c in ("path", "frame", "split") if c in names]).to_pylist()
    root = Path(index).resolve().parents[2]  # <root>/<dataset>/index/frames.parquet
    return [{"path": root / r["path"], "frame": None if r.get("frame") is None else int(r["frame"])}
            for r in rows if r["split"] == "val"]


def held_out_frames(index: Path, limit: int = 8) -> list[Path]:
    """Paths of up to ``limit`` ``split == val`` frames of a curated ``frames.parquet``."""
    return [r["path"] for r in held_out_rows(index)][:limit]


def run(out: Path, n: int = 6, hw: tuple[int, int] = (96, 320), index: Path | None = None) -> dict[str, Path]:
    """Run the whole demo into ``out``; returns the written table paths."""
    from PIL import Image

    from kbr.eval.panel import write_panels
    from kbr.eval.predict import save_preds
    from kbr.eval.render import write_table
    from kbr.eval.runner import run_predict, run_score
    from kbr.eval.table import build_table, load_results
    from kbr.eval.targets import save_targets

    out = Path(out)
    images, depth, K = render_scene(n, hw)
    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, img in enumerate(images):
        paths.append(img_dir / f"{i:05d}.png")
        Image.fromarray(img).save(paths[-1])
    targets = save_targets(out / "targets" / "demo.npz", depth, K, images=paths, dataset="demo", cloud=True)

    model = build_row_prior(out / "models" / "row_prior.pt")
    run_predict(model, targets, out / "preds" / "row_prior.npz", size=hw, viz=out / "viz" / "row_prior")
    run_score(out / "preds" / "row_prior.npz", targets, out / "results" / "row_prior" / "demo.json",
              max_depth=80.0, model="row_prior")
    for seed in (0, 1):
        pred = noisy_prediction(depth, seed)
        save_preds(out / "preds" / f"noisy_depth_seed{seed}.npz", pred)
        run_score(out / "preds" / f"noisy_depth_seed{seed}.npz", targets,
                  out / "results" / "noisy_depth" / f"seed{seed}" / "demo.json", max_depth=80.0, model="noisy_depth")
    write_panels(out / "viz" / "noisy_depth", paths, noisy_prediction(depth, 0), depths=depth)

    if index is not None and Path(index).is_file():
        frames = held_out_frames(index)
        if frames:
            frame_dir = out / "held_out"
            frame_dir.mkdir(parents=True, exist_ok=True)
            for p in frames:  # a folder of the held-out frames, so that predict reads them as any user folder
                link = frame_dir / f"{p.parent.parent.name}_{p.parent.name}_{p.name}"
                if not link.exists():
                    link.write_bytes(p.read_bytes())
            run_predict(model, frame_dir, out / "preds" / "held_out.npz", viz=out / "viz" / "held_out")

    sources = [str(out / "results" / "row_prior"), str(out / "results" / "noisy_depth")]
    table = build_table(load_results(sources), ref="row_prior", models=["row_prior", "noisy_depth"])
    return write_table(table, out / "tables")


def main(argv: list[str] | None = None) -> None:
    """Run the demo from the command line and print the table.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).
    """
    ap = argparse.ArgumentParser(prog="python -m kbr.eval.demo", description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="output folder")
    ap.add_argument("--frames", type=int, default=6, help="rendered frames")
    ap.add_argument("--index", type=Path, default=None, help="a curated frames.parquet: visualise its val frames")
    args = ap.parse_args(argv)
    paths = run(args.out, n=args.frames, index=args.index)
    print(paths["md"].read_text())
    print("written: " + ", ".join(str(p) for p in paths.values()))


if __name__ == "__main__":
    main()
