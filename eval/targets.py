"""The targets NPZ contract and per-dataset evaluation defaults.

A targets NPZ holds one evaluation split:

- ``depth`` (N, H, W) float32 metres, 0 = invalid;
- ``K`` (N, 4, 4) float32 intrinsics at the depth resolution; ``load_targets`` also accepts (N, 3, 3), and a
  single (3, 3) or (4, 4) shared by all N items, and promotes them to (N, 4, 4);
- optional ``edge`` (N, H, W) bool depth-boundary masks (SYNS-Patches);
- optional ``images``: (N,) str paths of the input images (absolute, or relative to the NPZ's folder), or
  (N, h, w, 3) uint8 pixels;
- optional ``shape`` (N, 2) int: the true (H_i, W_i) of item i when the split mixes image sizes; ``depth`` is
  then zero-padded at the bottom/right to the largest size (padding keeps K exact and is invalid depth);
- optional ``dataset`` (str) naming an entry of ``DATASETS`` (evaluation defaults) and ``cloud`` (bool:
  whether K is the real camera, so that point-cloud metrics make sense);
- optional ``protocol`` (str): ``kbr`` or ``corrected``, the protocol the converter followed (``eval.protocol``).

The sizes, depth ranges and crops of ``DATASETS`` are those of the authors' ``cfg/eval/*.yaml`` and
``src/core/predictors.py`` (``BenchmarkPredictor.get_img_shape``) in jspenmar/slowtv_monodepth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from zipfile import BadZipFile

import numpy as np


@dataclass(frozen=True)
class DatasetSpec:
    """Evaluation defaults of one benchmark split, as in the KBR evaluation configs."""

    size: tuple[int, int]  # network input (h, w): width 640, height keeping the aspect ratio (multiple of 32)
    max_depth: float
    crop: str = "none"  # the crop the dataset's config asks for (see ``crop_for``)
    cloud: bool = True  # False where K is nominal: the table then reports delta < 1.25 instead of F-Score
    edges: bool = False  # depth-boundary masks: the edge metrics (SYNS-Patches)
    swap_crop: bool = True  # False where the authors' swapped crop flags could not have run (KITTI Eigen)

    def crop_for(self, protocol: str) -> str:
        """The crop scoring applies by default under ``protocol``.

        The authors' evaluator swaps its two crop flags (``src/core/evaluator.py`` ``get_mask``: the Eigen flag
        applies the NYUD mask and the NYUD flag the Eigen mask), so under ``kbr`` a dataset configured with
        one crop is scored with the other; ``corrected`` applies the crop the config names. KITTI Eigen keeps its
        Garg crop under ``kbr`` too (``swap_crop`` False): the swapped flag would apply the NYUD mask, whose 480x640
        assertion stops their evaluator on KITTI; monodepth_benchmark's evaluator and monodepth2 apply the Garg crop.
        """
        if protocol == "kbr" and self.swap_crop:
            return {"nyud": "eigen", "eigen": "nyud"}.get(self.crop, self.crop)
        return self.crop


# In the order of the authors' headline table (api/eval/generate_tables.py ``main``), then the others.
DATASETS: dict[str, DatasetSpec] = {
    "kitti_eigen_benchmark": DatasetSpec((192, 640), 100.0),
    "mannequin": DatasetSpec((384, 640), 100.0),
    "ddad": DatasetSpec((416, 640), 250.0),  # 1216x1936 -> 416x640, as the authors predict it
    "diode_outdoor": DatasetSpec((480, 640), 150.0, cloud=False),
    "sintel": DatasetSpec((288, 640), 100.0),
    "syns_test": DatasetSpec((192, 640), 100.0, edges=True),
    "diode_indoors": DatasetSpec((480, 640), 150.0, cloud=False),
    "nyud": DatasetSpec((480, 640), 100.0, crop="nyud", cloud=False),
    "tum": DatasetSpec((480, 640), 100.0, cloud=False),
    "syns_val": DatasetSpec((192, 640), 100.0, edges=True),
    "kitti_eigen": DatasetSpec((192, 640), 80.0, crop="eigen", swap_crop=False),  # raw velodyne, Garg crop, 80 m
    "kitti_eigen_zhou": DatasetSpec((192, 640), 100.0),
}
HEADLINE = ("kitti_eigen_benchmark", "mannequin", "ddad", "diode_outdoor", "sintel", "syns_test", "diode_indoors",
            "nyud", "tum")
# Older names: targets NPZs written before SYNS-Patches' splits became two datasets hold the val split.
ALIASES = {"syns_patches": "syns_val"}


def canonical_dataset(name: str | None) -> str | None:
    """A dataset name with the old aliases (``syns_patches`` -> ``syns_val``) resolved."""
    return ALIASES.get(name, name) if name else name


def default_size(h: int, w: int, width: int = 640, multiple: int = 32) -> tuple[int, int]:
    """Network input size for an (h, w) image: ``width`` wide, aspect kept, height rounded to ``multiple``."""
    return max(multiple, int(round(h * width / w / multiple)) * multiple), width


@dataclass
class Targets:
    """A loaded targets NPZ (see the module docstring)."""

    depth: np.ndarray
    K: np.ndarray
    edge: np.ndarray | None = None
    images: list[str] | np.ndarray | None = None
    shape: np.ndarray | None = None
    dataset: str | None = None
    cloud: bool | None = None
    protocol: str | None = None

    def __len__(self) -> int:
        return len(self.depth)

    def item(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(depth (H_i, W_i), K (4, 4), edge (H_i, W_i) or None) of item ``i``, padding removed."""
        d, e = self.depth[i], None if self.edge is None else self.edge[i]
        if self.shape is not None:
            h, w = (int(x) for x in self.shape[i])
            d = d[:h, :w]
            e = None if e is None else e[:h, :w]
        return d, self.K[i], e

    @property
    def spec(self) -> DatasetSpec | None:
        """The KBR settings of this dataset, or None for an unknown one."""
        return DATASETS.get(self.dataset or "")


def validate(t: Targets, name: str = "targets") -> None:
    """Check shapes and dtypes of a ``Targets``; raise ``ValueError`` naming the field."""
    if t.depth.ndim != 3:
        raise ValueError(f"{name}: depth must be (N, H, W), got {t.depth.shape}")
    n = len(t.depth)
    if t.K.shape != (n, 4, 4):
        raise ValueError(f"{name}: K must be ({n}, 4, 4), got {t.K.shape}")
    if t.edge is not None and t.edge.shape != t.depth.shape:
        raise ValueError(f"{name}: edge {t.edge.shape} does not match depth {t.depth.shape}")
    if t.images is not None and len(t.images) != n:
        raise ValueError(f"{name}: {len(t.images)} images for {n} depth maps")
    if t.shape is not None and (t.shape.shape != (n, 2) or (t.shape > np.array(t.depth.shape[1:])).any()):
        raise ValueError(f"{name}: shape must be ({n}, 2) within {t.depth.shape[1:]}, got {t.shape.shape}")
    if not np.isfinite(t.depth).all():
        raise ValueError(f"{name}: depth holds NaN/inf (use 0 for invalid pixels)")


def save_targets(path: Path, depth, K, edge=None, images=None, shape=None, dataset: str | None = None,
                 cloud: bool | None = None, protocol: str | None = None) -> Path:
    """Write a targets NPZ atomically (temporary name, then rename).

    Args:
        path: output ``.npz``.
        depth: (N, H, W) depth in metres (0 = invalid), or a list of (H_i, W_i) maps of mixed sizes
            (zero-padded, and ``shape`` recorded).
        K: (N, 4, 4) or (N, 3, 3) intrinsics at the depth resolution, or one (3, 3) / (4, 4) for all.
        edge: optional (N, H, W) bool (or a list matching ``depth``).
        images: optional list of N image paths (stored relative to ``path``'s folder when inside it) or
            (N, h, w, 3) uint8.
        shape: optional (N, 2) valid sizes (computed when ``depth`` is a list of mixed sizes).
        dataset: optional name from ``DATASETS``.
        cloud: optional; default ``DATASETS[dataset].cloud`` or True.
        protocol: optional ``kbr`` or ``corrected``: the protocol the converter followed.

    Returns:
        ``path``.
    """
    path = Path(path)
    if isinstance(depth, (list, tuple)):
        depth, sizes = stack_padded(depth)
        if edge is not None:
            edge, _ = stack_padded([np.asarray(e, dtype=bool) for e in edge])
        if shape is None and len({tuple(s) for s in sizes}) > 1:
            shape = sizes
    depth = np.asarray(depth, dtype=np.float32)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    if cloud is None:
        cloud = DATASETS[dataset].cloud if dataset in DATASETS else True
    arrays = {"depth": depth, "K": promote_K(K, len(depth), str(path)), "cloud": np.array(bool(cloud))}
    if edge is not None:
        arrays["edge"] = np.asarray(edge, dtype=bool)
    if shape is not None:
        arrays["shape"] = np.asarray(shape, dtype=np.int32)
    if dataset:
        arrays["dataset"] = np.array(dataset)
    if protocol:
        from kbr.eval.protocol import check_protocol

        arrays["protocol"] = np.array(check_protocol(protocol))
    if images is not None:
        if isinstance(images, np.ndarray) and images.dtype == np.uint8:
            arrays["images"] = images
        else:
            arrays["images"] = np.array([_relative(Path(p), path.parent.resolve()) for p in images])
    t = Targets(depth=arrays["depth"], K=arrays["K"], edge=arrays.get("edge"), images=arrays.get("images"),
                shape=arrays.get("shape"))
    validate(t, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return path


def _relative(p: Path, root: Path) -> str:
    p = p.resolve()
    try:
        return str(p.relative_to(root))
    except ValueError:
        return str(p)


def promote_K(K: np.ndarray, n: int, name: str = "targets") -> np.ndarray:
    """(N, 4, 4) float32 intrinsics from (N, 4, 4), (N, 3, 3), or one (3, 3) / (4, 4) shared by all N items.

    Args:
        K: the intrinsics as stored.
        n: the number of items N.
        name: what to call the file in the error.

    Returns:
        (n, 4, 4) float32, ``K[:, 3, 3] = 1`` where it was 3x3.

    Raises:
        ValueError: any other shape, or a focal length that is not positive and finite (an all-zero K): one line
            naming ``name``, the field ``K`` and the first such item.
    """
    from kbr.eval.geometry import pad_K

    K = np.asarray(K)
    if K.shape in ((3, 3), (4, 4)):
        K = np.broadcast_to(K, (n, *K.shape))
    if K.ndim != 3 or len(K) != n or K.shape[1:] not in ((3, 3), (4, 4)):
        raise ValueError(f"{name}: field 'K' must be (N, 3, 3), (N, 4, 4), (3, 3) or (4, 4) with N = {n} "
                         f"depth maps, got {K.shape}")
    fx, fy = K[:, 0, 0].astype(np.float64), K[:, 1, 1].astype(np.float64)
    bad = np.flatnonzero(~(np.isfinite(fx) & np.isfinite(fy) & (fx > 0) & (fy > 0)))
    if len(bad):
        i = int(bad[0])
        raise ValueError(f"{name}: field 'K' of item {i} has focal lengths fx={fx[i]:g}, fy={fy[i]:g}: they must be "
                         f"positive and finite ({len(bad)} of {n} items)")
    return pad_K(K.astype(np.float32))


def read_npz_array(path: Path, key: str | None, what: str) -> np.ndarray | None:
    """Array ``key`` of an NPZ file (``key`` None: only check that it is one, and return None).

    Raises:
        ValueError: garbage, a bare ``.npy``, pickled arrays or no ``key``: one line naming the file (``what``).
    """
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, EOFError, ValueError, BadZipFile) as e:  # numpy takes what it cannot parse for a pickle
        why = "not a zip archive" if "pickle" in str(e) else (str(e).splitlines()[0] if str(e) else type(e).__name__)
        raise ValueError(f"{path}: not a {what} ({why})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not a {what} (a bare .npy array, not an NPZ archive with {key!r})")
    with z:
        if key is None:
            return None
        if key not in z.files:
            raise ValueError(f"{path}: a {what} needs {key!r} (has {sorted(z.files)})")
        try:
            return z[key]
        except (OSError, EOFError, ValueError, BadZipFile) as e:
            raise ValueError(f"{path}: {key!r} cannot be read ({str(e).splitlines()[0]})") from None


def load_targets(path: Path) -> Targets:
    """Read and validate a targets NPZ; image paths are resolved against the NPZ's folder.

    ``K`` may be stored as (N, 3, 3), (N, 4, 4), or one (3, 3) / (4, 4) for all items (see ``promote_K``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such targets file")
    read_npz_array(path, None, "targets NPZ")  # garbage or a bare array: one line naming the file
    try:
        return _load_targets(path)
    except (OSError, EOFError, BadZipFile) as e:
        raise ValueError(f"{path}: a corrupt targets NPZ ({str(e).splitlines()[0] if str(e) else e!r})") from None


def _load_targets(path: Path) -> Targets:
    with np.load(path, allow_pickle=False) as z:
        if "depth" not in z or "K" not in z:
            raise ValueError(f"{path}: a targets NPZ needs 'depth' and 'K' (has {sorted(z.files)})")
        images = z["images"] if "images" in z else None
        if images is not None and images.dtype.kind == "U":
            images = [str(p if Path(p).is_absolute() else (path.parent / p)) for p in images.tolist()]
        depth = z["depth"].astype(np.float32, copy=False)
        if depth.ndim != 3:
            raise ValueError(f"{path}: field 'depth' must be (N, H, W), got {depth.shape}")
        t = Targets(depth=depth, K=promote_K(z["K"], len(depth), str(path)),
                    edge=z["edge"] if "edge" in z else None, images=images,
                    shape=z["shape"] if "shape" in z else None,
                    dataset=canonical_dataset(str(z["dataset"])) if "dataset" in z else None,
                    cloud=bool(z["cloud"]) if "cloud" in z else None,
                    protocol=str(z["protocol"]) if "protocol" in z else None)
    validate(t, str(path))
    return t


def stack_padded(maps: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack (H_i, W_i) maps into (N, H_max, W_max), zero-padding at the bottom/right.

    Returns:
        (stacked, sizes (N, 2) int32).
    """
    if not maps:
        raise ValueError("no maps to stack")
    sizes = np.array([m.shape[:2] for m in maps], dtype=np.int32)
    h, w = sizes.max(axis=0)
    out = np.zeros((len(maps), h, w) + maps[0].shape[2:], dtype=maps[0].dtype)
    for i, m in enumerate(maps):
        out[i, : m.shape[0], : m.shape[1]] = m
    return out, sizes
