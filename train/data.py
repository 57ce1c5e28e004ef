"""Training data from curated ``frames.parquet`` indexes: target + support frames, mixing, augmentation.

A sample is a pure function of its key ``(dataset, target, seed, batch_seed)``: the support gap ``k``, retries,
flips and photometric parameters come from ``numpy.random.default_rng(seed)``; the batch's AR-Aug geometry
(``train.araug.ar_plan``: one ratio, crop and output size for every sample of a batch) from ``batch_seed``,
which the batch sampler gives every key of a batch. The sampler (``train.loader``, with the mixing of datasets and
the collation) draws the keys per epoch from ``(seed, epoch)``, so a run resumed mid-epoch sees exactly the
batches it would have seen.

Frames are read at their stored size: the batch's crop is taken from the stored pixels and resized once to
the batch's output size (as the authors load 720x1280 / 376x1242 frames and crop those, jspenmar/slowtv_monodepth
cfg/kbr/default.yaml, src/core/aspect_ratio.py), JPEGs decoded at a reduced DCT scale when the resize allows it.

Views of a sample are ordered ``[target, target - k, target + k]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from PIL import Image

from kbr.curate.index import index_problem
from kbr.train.araug import ARPlan, ar_plan, box_intrinsics, plan_box
from kbr.train.augment import AugConfig, batch_fill, photometric, photometric_plan
from kbr.train.geometry import flip_intrinsics, scale_intrinsics

# KBR's support-gap ranges: handheld video U{1..5}, CribsTV U{1..3}, driving k = 1.
K_MAX = {"driving": 1, "cribstv": 3, "default": 5}
COLUMNS = ("video_id", "segment", "frame", "path", "width", "height", "split", "category", "fx", "fy", "cx", "cy")


class DataError(ValueError):
    """A curated dataset that cannot be trained on (missing index, no usable targets, no intrinsics)."""


def lookup_key(table: dict, name: str, category: str | None = None) -> str:
    """Which key of a per-dataset table applies: the category, then the name, then a name prefix, then ``default``.

    ``cribstv`` matches ``cribstv_demo`` and ``cribstv_mytours``, ``kitti`` matches ``kitti_raw``: the dataset
    folder's name picks the per-dataset values (``data.sizes``, ``data.n_per_epoch``, ``data.k_max``).
    """
    for key in (category, name):
        if key is not None and key in table:
            return key
    for prefix in table:
        if prefix != "default" and name.startswith(prefix):
            return prefix
    return "default"


def lookup(table: dict, name: str, category: str | None = None) -> object:
    """A per-dataset table's value for a dataset (the key :func:`lookup_key` picks)."""
    return table[lookup_key(table, name, category)]


@dataclass
class DatasetSpec:
    """One curated dataset: ``path`` is ``DIR/<dataset>`` (frames' paths are relative to ``DIR``).

    Attributes:
        path: the dataset folder.
        size: network (h, w): validation, and training without AR-Aug.
        n_per_epoch: training samples an epoch draws.
        k_max: support-gap ranges.
        draft: decode JPEGs at a reduced DCT scale when the resize allows it (Pillow ``Image.draft``).
    """

    path: Path
    size: tuple[int, int] = (384, 640)
    n_per_epoch: int | None = None
    k_max: dict = field(default_factory=lambda: dict(K_MAX))
    draft: bool = True

    @property
    def name(self) -> str:
        """The dataset's name (the folder's)."""
        return Path(self.path).name

    @property
    def root(self) -> Path:
        """``DIR``, the folder frames' paths are relative to."""
        return Path(self.path).parent


def load_image(path: Path, size: tuple[int, int], box: tuple[float, float, float, float] | None = None,
               draft: bool = True, expect_hw: tuple[int, int] | None = None,
               uint8: bool = False) -> tuple[torch.Tensor, tuple[int, int]]:
    """Decode an image, crop ``box`` out of it and resize the crop to ``size`` (h, w), in one antialiased resample.

    Pixel (u, v) of the result shows stored point ``((u + 0.5) * w / size_w + x0 - 0.5, ...)``: exactly what
    ``train.araug.box_intrinsics`` does to K. With ``draft``, a JPEG is decoded at the smallest DCT scale
    (1/2, 1/4, 1/8) that still leaves the crop at least ``size``; the box is mapped onto the reduced image, so
    the geometry is unchanged.

    Args:
        path: the image file.
        size: output (h, w).
        box: (y0, x0, h, w) in stored pixels (fractions allowed); None: the whole image.
        draft: allow reduced-scale JPEG decoding.
        expect_hw: the stored (height, width) the index records; a file of another size is an error.
        uint8: return the 8-bit pixels (a quarter of the bytes to pass from a loader worker);
            ``x.float() / 255`` is the float image, to the bit.

    Returns:
        ((3, h, w) float32 in [0, 1], or uint8, the stored (height, width)).

    Raises:
        DataError: an unreadable file, or one whose size is not ``expect_hw``.
    """
    try:
        with Image.open(path) as im:
            W, H = im.size
            if expect_hw is not None and (H, W) != tuple(expect_hw):
                raise DataError(f"{path}: stored {H}x{W}, the index says {expect_hw[0]}x{expect_hw[1]}")
            y0, x0, h, w = (0.0, 0.0, H, W) if box is None else box
            scale = 1.0
            if draft and im.format == "JPEG":
                want = (math.ceil(W * size[1] / w), math.ceil(H * size[0] / h))
                if want[0] < W and want[1] < H:
                    res = im.draft("RGB", want)
                    if res is not None:
                        scale = W / res[1][2]
            im = im.convert("RGB")
            src = (x0 / scale, y0 / scale, (x0 + w) / scale, (y0 + h) / scale)
            if src != (0, 0, im.width, im.height) or im.size != (size[1], size[0]):
                im = im.resize((size[1], size[0]), Image.Resampling.BILINEAR, box=src)
            arr = np.asarray(im)
    except DataError:
        raise
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: cannot read image ({e})") from None
    x = torch.from_numpy(arr.copy()).permute(2, 0, 1)
    return (x.contiguous() if uint8 else x.float().div_(255)), (H, W)


class SupportDataset(torch.utils.data.Dataset):
    """Targets of one split of one curated dataset, each with its supports at ``frame -k`` and ``frame +k``.

    Args:
        spec: the dataset.
        split: ``train`` or ``val`` targets (gap frames serve as supports only).
        aug: augmentation settings (``AugConfig.off()`` for validation).
        fixed_supp: always k = 1 (the fixed-support ablation).
        require_K: fail unless every target has intrinsics (fixed K: the loss uses them).
        max_retries: draws of another item when a support is missing, before a guaranteed k = 1 fallback.
        test_supports: a ``test`` frame (an imported benchmark frame) may be a support, never a target: the
            authors' loaders read a target's neighbours from every frame of its drive or clip
            (``src/datasets/kitti_raw_lmdb.py``); False: a test frame is neither, so no test image reaches the loss.
        video_K: ``first``: every frame takes its video's first frame's K (the lowest frame number with K), scaled
            to its stored size, as the authors keep one K per Mannequin clip (``api/data/lmdb/mannequin.py``
            ``Ks[0]``); ``frame``: each frame its own, and a target without one is refused under ``require_K``.
        defer_photometric: samples carry ``aug_plan`` (the photometric draws) instead of ``aug``, and uint8
            ``imgs``; the trainer applies the plans per batch on its device (``train.augment.apply_batch``).

    Raises:
        DataError: no index, an empty index, no train frame at all (for ``split="train"``), or no target with
            both ±1 supports.
    """

    def __init__(self, spec: DatasetSpec, split: str = "train", aug: AugConfig | None = None,
                 fixed_supp: bool = False, require_K: bool = False, max_retries: int = 10,
                 defer_photometric: bool = False, test_supports: bool = True, video_K: str = "first"):
        self.spec, self.split = spec, split
        self.defer_photometric = defer_photometric
        self.aug = aug if aug is not None else AugConfig()
        self.fixed_supp, self.max_retries = fixed_supp, max_retries
        index = Path(spec.path) / "index" / "frames.parquet"
        if not index.is_file():
            raise DataError(f"{index}: no frames index (run `kbr curate all` first)")
        unpaired = index_problem(Path(spec.path).parent, Path(spec.path).name)  # a kill between a build's renames
        if unpaired:
            raise DataError(unpaired)
        t = pq.read_table(index, columns=list(COLUMNS))
        cols = {c: t.column(c).to_numpy(zero_copy_only=False) for c in COLUMNS}
        group = np.unique(np.char.add(cols["video_id"].astype(str), np.char.add("/", cols["segment"].astype(str))),
                          return_inverse=True)[1]
        key = group.astype(np.int64) * (1 << 32) + cols["frame"].astype(np.int64)
        order = np.argsort(key, kind="stable")
        self.key = key[order]
        self.cols = {c: v[order] for c, v in cols.items()}
        self.kmax = np.array([int(lookup(spec.k_max, spec.name, c)) for c in self.cols["category"]])
        for c in ("fx", "fy", "cx", "cy"):
            self.cols[c] = np.array([np.nan if v is None else v for v in self.cols[c]], dtype=np.float64)
        if video_K == "first":
            self._first_K()
        elif video_K != "frame":
            raise ValueError(f"video_K must be first or frame, got {video_K!r}")
        self.has_K = ~np.isnan(self.cols["fx"])
        hw, count = np.unique(np.stack([self.cols["height"], self.cols["width"]], 1).astype(np.int64), axis=0,
                              return_counts=True)
        self.src_hw = tuple(int(v) for v in hw[np.argmax(count)])  # the plans' source shape: the commonest size
        split_col = self.cols["split"].astype(str)
        forbidden = "val" if split == "train" else "train"
        # supports never cross the train/val split; test frames (imported KITTI/Mannequin) are never targets, and
        # supports only with test_supports (the authors')
        self.usable = (split_col != forbidden) & (test_supports | (split_col != "test"))
        cand = np.flatnonzero(split_col == split)
        if len(split_col) == 0:
            raise DataError(f"no frames in {spec.path} (its index is empty): curate with more --keep or less "
                            "--trim-s")
        if len(cand) == 0 and split == "train":
            raise DataError(f"no train frames in {spec.path} (every frame is val or gap): curate with a smaller "
                            "--split-gap, less --trim-s or more --keep")
        self.targets = cand[self._ok(cand, 1)]
        if len(self.targets) == 0:
            raise DataError(f"{index}: no {split} frame has both its ±1 support frames")
        if require_K and not self.has_K[self.targets].all():
            raise DataError(f"{index}: learned intrinsics are off but {int((~self.has_K[self.targets]).sum())} "
                            f"{split} frames have no fx/fy/cx/cy" + (" (data.video_K=first gives a frame its "
                                                                     "video's first K)" if video_K == "frame" else ""))

    def __len__(self) -> int:
        return len(self.targets)

    def _first_K(self) -> None:
        """Give every frame its video's first frame's K (the lowest frame number with K), scaled to its size."""
        c = self.cols
        vids = np.unique(c["video_id"].astype(str), return_inverse=True)[1]
        with_K = np.flatnonzero(~np.isnan(c["fx"]))
        if len(with_K) == 0:
            return
        ordered = with_K[np.lexsort((c["frame"][with_K], vids[with_K]))]
        firsts = ordered[np.unique(vids[ordered], return_index=True)[1]]
        first_of = np.full(vids.max() + 1, -1)
        first_of[vids[firsts]] = firsts
        src = first_of[vids]
        rows = np.flatnonzero(src >= 0)
        src = src[rows]
        sx = c["width"][rows].astype(np.float64) / c["width"][src]
        sy = c["height"][rows].astype(np.float64) / c["height"][src]
        fx, fy, cx, cy = (c[k][src].copy() for k in ("fx", "fy", "cx", "cy"))
        c["fx"][rows], c["cx"][rows] = fx * sx, cx * sx
        c["fy"][rows], c["cy"][rows] = fy * sy, cy * sy

    def neighbour(self, rows: np.ndarray, offset: int | np.ndarray) -> np.ndarray:
        """Row of ``frame + offset`` in the same video/segment for each row, or -1."""
        want = self.key[rows] + offset
        j = np.searchsorted(self.key, want).clip(0, len(self.key) - 1)
        found = (self.key[j] == want) & self.usable[j]
        return np.where(found, j, -1)

    def _ok(self, rows: np.ndarray, k: int | np.ndarray) -> np.ndarray:
        return (self.neighbour(rows, -k) >= 0) & (self.neighbour(rows, k) >= 0)

    def resolve(self, index: int, rng: np.random.Generator) -> tuple[int, int, int]:
        """(target row, k, retries used): draw k; on a missing support redraw the item, boundedly."""
        row = int(self.targets[index])
        for attempt in range(self.max_retries):
            k = 1 if self.fixed_supp else int(rng.integers(1, self.kmax[row] + 1))
            if self._ok(np.array([row]), k)[0]:
                return row, k, attempt
            row = int(self.targets[rng.integers(len(self.targets))])
        return row, 1, self.max_retries  # every target has its ±1 supports by construction

    def K_at(self, row: int, size: tuple[int, int]) -> torch.Tensor:
        """(3, 3) intrinsics of frame ``row`` resized to ``size`` (h, w); the identity when it has none."""
        return scale_intrinsics(self.K_stored(row), size[1] / float(self.cols["width"][row]),
                                size[0] / float(self.cols["height"][row])) if self.has_K[row] else torch.eye(3)

    def K_stored(self, row: int) -> torch.Tensor:
        """(3, 3) intrinsics of frame ``row`` at its stored size; the identity when it has none."""
        c = self.cols
        if not self.has_K[row]:
            return torch.eye(3)
        return torch.tensor([[c["fx"][row], 0.0, c["cx"][row]], [0.0, c["fy"][row], c["cy"][row]], [0.0, 0.0, 1.0]],
                            dtype=torch.float32)

    def stored_hw(self, row: int) -> tuple[int, int]:
        """(height, width) frame ``row`` is stored at."""
        return int(self.cols["height"][row]), int(self.cols["width"][row])

    def plan(self, batch_seed: int) -> ARPlan:
        """The AR-Aug geometry of the batch whose seed is ``batch_seed`` (the same for all its samples)."""
        return ar_plan(self.src_hw, tuple(self.spec.size), self.aug, np.random.default_rng([int(batch_seed), 7]))

    def __getitem__(self, key) -> dict:
        """Sample ``key``: an index, ``(index, seed)`` or ``(index, seed, batch_seed)`` (the loader's).

        Returns:
            ``imgs`` and ``aug`` (3, 3, h, w) (clean and augmented views), ``K`` (3, 3) at (h, w), ``has_K``,
            ``k``, ``retries``, ``row``, ``seed`` and ``meta``: ``video_id``, ``frame``, ``src_hw`` (stored size),
            ``box`` (y0, x0, h, w: the stored region shown), ``crop_hw``, ``out_hw``, ``ratio`` (AR-Aug label or
            None) and ``augs`` (names of what was applied). With ``defer_photometric``, ``aug_plan`` (the
            sample's :func:`train.augment.photometric_plan`) replaces ``aug`` and ``imgs`` are uint8 (0-255).
        """
        if isinstance(key, (int, np.integer)):
            index, seed, batch_seed = key, index_seed(key), None
        else:
            index, seed, batch_seed = (*key, None)[:3]
        rng = np.random.default_rng(seed)
        row, k, retries = self.resolve(int(index), rng)
        rows = [row, int(self.neighbour(np.array([row]), -k)[0]), int(self.neighbour(np.array([row]), k)[0])]
        plan = self.plan(index_seed(int(seed)) if batch_seed is None else batch_seed)
        out_hw = tuple(plan.out_hw)
        boxes = [plan_box(self.stored_hw(r), plan, self.src_hw) for r in rows]
        imgs = torch.stack([load_image(self.spec.root / str(self.cols["path"][r]), out_hw, b, self.spec.draft,
                                       self.stored_hw(r), uint8=self.defer_photometric)[0]
                            for r, b in zip(rows, boxes)])
        K = box_intrinsics(self.K_stored(row), boxes[0], out_hw) if self.has_K[row] else torch.eye(3)
        augs = [] if plan.label is None else [f"araug {plan.label}"]
        if rng.random() < self.aug.flip:
            imgs = imgs.flip(-1)
            K = flip_intrinsics(K, out_hw[1])
            augs.append("flip")
        fill = batch_fill(index_seed(int(seed)) if batch_seed is None else batch_seed)  # CutOut's, per iteration
        if self.defer_photometric:  # the same draws; applied per batch on the device (train.augment.apply_batch)
            views = {"aug_plan": photometric_plan(self.aug, rng, out_hw, fill, log=augs)}
        else:
            views = {"aug": photometric(imgs, self.aug, rng, fill, log=augs)}
        meta = {"video_id": str(self.cols["video_id"][row]), "frame": int(self.cols["frame"][row]),
                "src_hw": list(self.stored_hw(row)), "box": [float(v) for v in boxes[0]],
                "crop_hw": [int(boxes[0][2]), int(boxes[0][3])], "out_hw": list(out_hw), "ratio": plan.label,
                "augs": augs}
        return {"imgs": imgs, **views, "K": K, "has_K": bool(self.has_K[row]), "k": k, "retries": retries,
                "row": row, "seed": int(seed), "meta": meta}

    def spread(self, n: int, seed: int = 0) -> np.ndarray:
        """``n`` target indices spread over every video (all when ``n >= len(self)``), sorted.

        Videos take turns (in a seeded order) until ``n`` are drawn, each giving a seeded random target not yet
        drawn; a video that runs out drops out. The validation sample: fixed for a seed, every video in it.
        """
        if n >= len(self):
            return np.arange(len(self))
        rng = np.random.default_rng(seed)
        vids = self.cols["video_id"][self.targets].astype(str)
        groups = [rng.permutation(np.flatnonzero(vids == v)) for v in np.unique(vids)]
        groups = [groups[i] for i in rng.permutation(len(groups))]
        take: list[int] = []
        depth = 0
        while len(take) < n:
            take += [int(g[depth]) for g in groups if depth < len(g)][:n - len(take)]
            depth += 1
        return np.sort(np.array(take, dtype=np.int64))


def index_seed(index: int) -> int:
    """The sample seed of a plain integer index (deterministic)."""
    return int(np.random.default_rng(int(index)).integers(1 << 62))
