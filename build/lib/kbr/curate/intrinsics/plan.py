"""What the intrinsics stage tries for a video: its parameters and the retry plan of COLMAP attempts.

Pure: no pycolmap, no files. `curate.intrinsics.estimate` runs the plan.
"""

from __future__ import annotations

from dataclasses import dataclass

from kbr.curate.intrinsics.camera import PARAM_NAMES


@dataclass(frozen=True)
class IntrinsicsParams:
    """Every knob of the stage; all but the last group change the stored key (and so re-run failures).

    Attributes:
        n_frames: frames per window (consecutive kept frames, one segment or adjacent ones).
        min_frames: a window with fewer frames is not tried (``too_few_frames`` when none is left).
        n_windows: windows tried per video, best motion first.
        seeds: seeds for COLMAP's RANSAC and mapper; attempt i of a combination takes the next one.
        models: COLMAP camera models, preferred first.
        focal_priors: initial focal lengths as multiples of the longer image side, tried in order
            (COLMAP's own default is 1.2).
        max_attempts: mappings tried per video before giving up (the bootstrap attempt comes on top).
        bootstrap: when a later model passes, rerun the first model started from that focal length and prefer
            it if it passes too.
        min_registered_frac, min_registered: a model must register at least this fraction of the window
            and at least this many frames.
        fov_deg: accepted (min, max) field of view across the longer side, degrees.
        max_aspect: largest accepted ``|fx / fy - 1|`` (models with two focal lengths).
        max_reproj_px: largest accepted mean reprojection error, pixels.
        min_motion: windows whose motion score is below this are not tried (``no_parallax`` when none is
            left); 0 tries every window.
        motion_candidates: at most this many candidate windows are scored, spread evenly over the video.
        max_image_size: longer side SIFT runs at, pixels.
        max_num_features: SIFT features per image.
        overlap: sequential matching neighbours (plus quadratic ones at 2**k).
        refine_principal_point: let bundle adjustment move cx, cy (off: they stay at the image centre, as in
            COLMAP's default; video rarely constrains them).
        ba_global_ratio: global bundle adjustment whenever the model grew by this factor (COLMAP: 1.1).
        max_mapping_s: per-attempt limit on the mapper where pycolmap supports one (4.x); -1 for none.
    """

    n_frames: int = 200
    min_frames: int = 30
    n_windows: int = 2
    seeds: tuple[int, ...] = (42, 195, 335, 558, 724)
    models: tuple[str, ...] = ("SIMPLE_RADIAL", "SIMPLE_PINHOLE")
    focal_priors: tuple[float, ...] = (0.8, 1.2, 0.5)
    max_attempts: int = 12
    bootstrap: bool = True
    min_registered_frac: float = 0.5
    min_registered: int = 20
    fov_deg: tuple[float, float] = (30.0, 140.0)
    max_aspect: float = 0.05
    max_reproj_px: float = 2.0
    min_motion: float = 0.005
    motion_candidates: int = 16
    max_image_size: int = 1024
    max_num_features: int = 1024
    overlap: int = 8
    refine_principal_point: bool = False
    ba_global_ratio: float = 1.4
    max_mapping_s: float = 900.0

    def __post_init__(self) -> None:
        unknown = [m for m in self.models if m not in PARAM_NAMES]
        if unknown or not self.models:
            raise ValueError(f"models: {unknown or 'empty'}; choose from {', '.join(PARAM_NAMES)}")
        if not self.seeds or not self.focal_priors or any(f <= 0 for f in self.focal_priors):
            raise ValueError("seeds and focal_priors must be non-empty, focal priors > 0")
        if not 0 < self.fov_deg[0] < self.fov_deg[1] < 180:
            raise ValueError(f"fov_deg must satisfy 0 < min < max < 180, got {self.fov_deg}")
        if self.n_frames < 2 or self.min_frames < 2 or self.n_windows < 1 or self.max_attempts < 1:
            raise ValueError("n_frames, min_frames >= 2; n_windows, max_attempts >= 1")


@dataclass(frozen=True)
class Attempt:
    """One mapping of the retry plan: which window, camera model, focal prior and seed."""

    window: int
    model: str
    focal_prior: float  # multiple of the longer side
    seed: int


def retry_plan(params: IntrinsicsParams, n_windows: int) -> list[Attempt]:
    """The attempts to try, in order, at most `params.max_attempts`.

    Per window, every focal prior is tried with every model (preferred model first). Seeds alone rarely
    rescue a run that starts from a bad focal guess, so rather than spending five seeds on one combination,
    each combination takes the next seed; later rounds (when the budget allows) repeat the combinations with
    shifted seeds.
    """
    combos = [(w, f, m) for w in range(n_windows) for f in params.focal_priors for m in params.models]
    plan = []
    for r in range(len(params.seeds)):
        for c, (w, f, m) in enumerate(combos):
            plan.append(Attempt(w, m, f, params.seeds[(c + r) % len(params.seeds)]))
            if len(plan) == params.max_attempts:
                return plan
    return plan
