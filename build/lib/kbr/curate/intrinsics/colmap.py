"""The one module that talks to pycolmap: feature extraction, sequential matching, incremental mapping.

pycolmap is imported lazily inside each function, so ``import curate.intrinsics.colmap`` costs nothing and a missing
install is reported as a status (`available` returns None) rather than an import error at start-up.

The bindings were renamed in almost every release. This adapter covers three generations, checked by
introspection and an end-to-end run (eval/synth/room.py, f recovered within 0.5 %) on each of 3.11.1, 3.12.6,
3.13.0, 4.0.4 and 4.2.1 (`SUPPORTED`):

- 3.11/3.12: ``extract_features(..., camera_model=, sift_options=SiftExtractionOptions)`` and
  ``match_sequential(sift_options=SiftMatchingOptions, matching_options=SequentialMatchingOptions)``;
  the mapper has no seed option, only the global ``set_random_seed``; ``Database.open`` is a method and
  some counts are properties.
- 3.13: ``extraction_options=FeatureExtractionOptions`` (SIFT settings under ``.sift``),
  ``match_sequential(matching_options=FeatureMatchingOptions, pairing_options=SequentialPairingOptions)``,
  ``IncrementalPipelineOptions.random_seed``.
- 4.x: as 3.13, with the camera model moved from an argument into ``ImageReaderOptions.camera_model``.

Features and matches do not depend on the camera model or the focal guess (images are read with no focal
prior, so two-view geometry is verified uncalibrated, with F and H only). So one database per image window
serves every (model, focal prior, seed) attempt: `set_camera` rewrites the shared camera before each
`map_incremental`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

SUPPORTED = ">=3.11,<5"  # the pip requirement this adapter was verified against
MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


class ColmapError(RuntimeError):
    """pycolmap raised, or returned something this adapter cannot read."""


@dataclass(frozen=True)
class MatchStats:
    """What matching found in one database.

    Attributes:
        n_images: images with features in the database.
        n_verified_pairs: image pairs that passed two-view geometric verification.
        max_inliers: the largest inlier count of any verified pair (0 when none).
        gpu: whether extraction and matching ran on a CUDA build.
    """

    n_images: int
    n_verified_pairs: int
    max_inliers: int
    gpu: bool


@dataclass(frozen=True)
class Mapped:
    """The largest model an incremental mapping produced.

    Attributes:
        model: COLMAP camera model name, e.g. ``SIMPLE_RADIAL``.
        width, height: the camera's image size in pixels (the size of the images COLMAP read).
        params: the camera's parameters in COLMAP's order for `model`, pixels for focal and principal
            point, dimensionless for distortion.
        registered: names of the registered images, sorted.
        n_models: how many separate models the mapper made (1 means the window held together).
        n_points: 3D points in the model.
        mean_reproj_error: mean reprojection error in pixels.
    """

    model: str
    width: int
    height: int
    params: tuple[float, ...]
    registered: tuple[str, ...]
    n_models: int
    n_points: int
    mean_reproj_error: float


def _pycolmap():
    import pycolmap  # lazy on purpose: an optional, heavy dependency

    return pycolmap


def available() -> str | None:
    """The installed pycolmap version, or None when it cannot be imported."""
    try:
        return str(_pycolmap().__version__)
    except Exception:  # ImportError, or a broken wheel failing to load its shared library
        return None


def has_gpu() -> bool:
    """True when the installed pycolmap is a CUDA build and a GPU is visible (SIFT and matching then run on it).

    An empty ``CUDA_VISIBLE_DEVICES`` (how Ray hides GPUs from a task that asked for none) means no GPU.
    """
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) == "":
        return False
    return bool(getattr(_pycolmap(), "has_cuda", False))


def quiet(level: int = 3) -> None:
    """Raise glog's threshold (0 info, 1 warning, 2 error, 3 fatal).

    Failures become status values, so COLMAP need not print them over a progress bar.
    """
    logging = getattr(_pycolmap(), "logging", None)
    if logging is not None and hasattr(logging, "minloglevel"):
        logging.minloglevel = level


def _set(obj, **values) -> None:
    """Set the attributes `obj` has; releases differ in which options exist."""
    for k, v in values.items():
        if hasattr(obj, k):
            setattr(obj, k, v)


def seed_all(seed: int) -> None:
    """Seed COLMAP's global PRNG (RANSAC in matching and mapping)."""
    pc = _pycolmap()
    if hasattr(pc, "set_random_seed"):
        pc.set_random_seed(int(seed))


def extract_and_match(db_path: Path, image_root: Path, image_names: list[str], *, max_image_size: int = 1024,
                      max_num_features: int = 4096, overlap: int = 10, num_threads: int = -1,
                      seed: int = 0) -> MatchStats:
    """SIFT features for `image_names` (one shared camera), then sequential matching with quadratic overlap.

    Args:
        db_path: database file to create (must not exist yet).
        image_root: folder the names are relative to.
        image_names: images in time order; sequential matching pairs neighbours by sorted name, so names must
            sort in time order (the frame stage's ``<segment>/<frame>.jpg`` layout does).
        max_image_size: longer side SIFT runs at (keypoints are scaled back to full size).
        max_num_features: SIFT features kept per image.  SIFT starts at the image's own resolution
            (``first_octave = 0``, COLMAP upsamples by 2 by default): 5x faster here, and plenty for intrinsics.
        overlap: each image is matched to the next `overlap` ones and to those ``2**k`` ahead.
        num_threads: CPU threads, -1 for all.
        seed: seeds RANSAC in the geometric verification.

    Raises:
        ColmapError: pycolmap failed.
    """
    pc = _pycolmap()
    gpu = has_gpu()
    device = pc.Device.cuda if gpu else pc.Device.cpu
    seed_all(seed)
    reader = pc.ImageReaderOptions()
    _set(reader, camera_model="SIMPLE_RADIAL")
    try:
        if hasattr(pc, "FeatureExtractionOptions"):  # 3.13+
            extraction = pc.FeatureExtractionOptions()
            _set(extraction, max_image_size=max_image_size, num_threads=num_threads, use_gpu=gpu)
            _set(extraction.sift, max_num_features=max_num_features, first_octave=0)
            kwargs = {"extraction_options": extraction}
            if "camera_model" in (pc.extract_features.__doc__ or ""):  # 3.13 still takes it as an argument
                kwargs["camera_model"] = "SIMPLE_RADIAL"
            pc.extract_features(str(db_path), str(image_root), list(image_names), camera_mode=pc.CameraMode.SINGLE,
                                reader_options=reader, device=device, **kwargs)
            matching = pc.FeatureMatchingOptions()
            _set(matching, num_threads=num_threads, use_gpu=gpu)
            pairing = pc.SequentialPairingOptions()
            _set(pairing, overlap=overlap, quadratic_overlap=True, loop_detection=False, num_threads=num_threads)
            verification = _verification(pc, seed)
            pc.match_sequential(str(db_path), matching_options=matching, pairing_options=pairing,
                                verification_options=verification, device=device)
        else:  # 3.11, 3.12
            sift = pc.SiftExtractionOptions()
            _set(sift, max_image_size=max_image_size, max_num_features=max_num_features, num_threads=num_threads,
                 use_gpu=gpu, first_octave=0)
            pc.extract_features(str(db_path), str(image_root), list(image_names), camera_mode=pc.CameraMode.SINGLE,
                                camera_model="SIMPLE_RADIAL", reader_options=reader, sift_options=sift,
                                device=device)
            sift_match = pc.SiftMatchingOptions()
            _set(sift_match, num_threads=num_threads, use_gpu=gpu)
            pairing = pc.SequentialMatchingOptions()
            _set(pairing, overlap=overlap, quadratic_overlap=True, loop_detection=False)
            pc.match_sequential(str(db_path), sift_options=sift_match, matching_options=pairing,
                                verification_options=_verification(pc, seed), device=device)
        db = _open_db(pc, db_path)
        try:
            n_images = _value(db.num_images)
            _, inliers = db.read_two_view_geometry_num_inliers()
            n_verified = _value(db.num_verified_image_pairs)
        finally:
            db.close()
    except Exception as e:  # pycolmap raises RuntimeError/ValueError/TypeError from C++ and from the bindings
        raise ColmapError(f"feature extraction/matching: {type(e).__name__}: {e}") from e
    return MatchStats(int(n_images), int(n_verified), int(max(inliers, default=0)), gpu)


def _value(x):
    """Counts are methods in 4.x and some are properties in 3.x."""
    return x() if callable(x) else x


def _open_db(pc, path: Path):
    """4.x opens with the static ``Database.open(path)``; 3.x with the constructor (its ``open`` is a method)."""
    if "self" not in (pc.Database.open.__doc__ or "").split("->")[0]:
        return pc.Database.open(str(path))
    return pc.Database(str(path))


def _verification(pc, seed: int):
    options = pc.TwoViewGeometryOptions()
    if hasattr(options, "ransac"):
        _set(options.ransac, random_seed=int(seed))
    return options


def set_camera(db_path: Path, model: str, focal_px: float) -> None:
    """Replace the database's single shared camera by `model` with focal `focal_px`, centred, no distortion.

    The camera carries no focal prior flag, so mapping treats the focal length as unknown and refines it.

    Raises:
        ColmapError: unknown model, or not exactly one camera in the database.
    """
    if model not in MODELS:
        raise ColmapError(f"unsupported camera model {model!r}; one of {', '.join(MODELS)}")
    pc = _pycolmap()
    try:
        db = _open_db(pc, db_path)
        try:
            cameras = db.read_all_cameras()
            if len(cameras) != 1:
                raise ColmapError(f"expected one shared camera, database has {len(cameras)}")
            old = cameras[0]
            make = getattr(pc.Camera, "create_from_model_name", None) or pc.Camera.create
            cam = make(old.camera_id, model, float(focal_px), old.width, old.height)
            cam.has_prior_focal_length = False
            db.update_camera(cam)
        finally:
            db.close()
    except ColmapError:
        raise
    except Exception as e:
        raise ColmapError(f"camera update: {type(e).__name__}: {e}") from e


def map_incremental(db_path: Path, image_root: Path, out_dir: Path, *, seed: int, num_threads: int = -1,
                    max_runtime_s: float = -1, min_model_size: int = 10, ba_global_ratio: float = 1.1,
                    refine_principal_point: bool = False) -> Mapped | None:
    """Incremental mapping with focal length and distortion refined.

    The principal point stays at the image centre unless `refine_principal_point` (COLMAP's default: it is
    poorly constrained by video).

    Args:
        db_path: a database filled by `extract_and_match`, camera set by `set_camera`.
        image_root: folder the image names are relative to.
        out_dir: where COLMAP writes its models (``<out_dir>/<i>/``).
        seed: seeds the mapper (releases without a mapper seed use the global PRNG only).
        num_threads: CPU threads, -1 for all.
        max_runtime_s: stop the mapper after this long, where the release supports it; -1 for no limit.
        min_model_size: smallest model COLMAP keeps.
        ba_global_ratio: run global bundle adjustment whenever the model grew by this factor (COLMAP's default
            1.1 makes it the bulk of the runtime on a 200-frame window; 1.4 roughly halves mapping time here).
        refine_principal_point: also refine the principal point in bundle adjustment.

    Returns:
        The largest model, or None when no model was made (no initial pair could be found or registered).

    Raises:
        ColmapError: pycolmap failed.
    """
    pc = _pycolmap()
    seed_all(seed)
    options = pc.IncrementalPipelineOptions()
    _set(options, random_seed=int(seed), num_threads=num_threads, extract_colors=False, multiple_models=True,
         min_model_size=min_model_size, ba_refine_focal_length=True, ba_refine_principal_point=refine_principal_point,
         ba_refine_extra_params=True, max_runtime_seconds=int(max_runtime_s) if max_runtime_s > 0 else -1,
         ba_global_frames_ratio=ba_global_ratio, ba_global_points_ratio=ba_global_ratio)
    for sub in ("mapper", "triangulation"):
        if hasattr(options, sub):
            _set(getattr(options, sub), random_seed=int(seed))
    os.makedirs(out_dir, exist_ok=True)
    try:
        models = pc.incremental_mapping(str(db_path), str(image_root), str(out_dir), options)
        if not models:
            return None
        rec = max(models.values(), key=lambda r: _value(r.num_reg_images))
        cameras = list(rec.cameras.values())
        if len(cameras) != 1:
            raise ColmapError(f"expected one shared camera, model has {len(cameras)}")
        cam = cameras[0]
        model = getattr(cam, "model_name", None) or cam.model.name
        names = sorted(rec.images[i].name for i in _value(rec.reg_image_ids))
        return Mapped(model=str(model), width=int(cam.width), height=int(cam.height),
                      params=tuple(float(p) for p in cam.params), registered=tuple(names), n_models=len(models),
                      n_points=int(_value(rec.num_points3D)),
                      mean_reproj_error=float(rec.compute_mean_reprojection_error()))
    except ColmapError:
        raise
    except Exception as e:
        raise ColmapError(f"incremental mapping: {type(e).__name__}: {e}") from e
