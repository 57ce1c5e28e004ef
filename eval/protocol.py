"""The two evaluation protocols and every way they differ.

- ``kbr`` (the default) reproduces what the authors' public code computed for the published KBR numbers
  (jspenmar/slowtv_monodepth, built on jspenmar/monodepth_benchmark), quirks included, so that a new model's
  row can sit in the same table as the paper's.
- ``corrected`` fixes those quirks. Its numbers are the better measurement, but they are not comparable
  with the published ones.

The protocol is chosen at ``kbr eval convert`` (some differences are in the targets NPZ: the intrinsics,
the image set) and at ``kbr eval score`` (masks, point-cloud metrics, edge metrics); both record it, and
scoring refuses a targets NPZ converted under the other protocol. ``DIFFERENCES`` lists each difference with
the authors' file it comes from; the README's protocol table is the same list.
"""

from __future__ import annotations

from dataclasses import dataclass

PROTOCOLS = ("kbr", "corrected")
DEFAULT_PROTOCOL = "kbr"


@dataclass(frozen=True)
class Difference:
    """One place where ``kbr`` and ``corrected`` compute different numbers.

    Attributes:
        key: a short name (used in the README and the tests).
        what: what differs.
        kbr: what the published pipeline does.
        corrected: what ``corrected`` does instead.
        why: why it matters.
        source: the authors' file (and function) that shows the ``kbr`` behaviour.
    """

    key: str
    what: str
    kbr: str
    corrected: str
    why: str
    source: str


DIFFERENCES: tuple[Difference, ...] = (
    Difference("kitti_K", "KITTI intrinsics: Eigen, Eigen-Zhou, Eigen-benchmark (convert)",
               "`K_02`/`K_03` of `calib_cam_to_cam.txt`: the unrectified camera",
               "`P_rect_02`/`P_rect_03`: the rectified camera the depth maps are in",
               "the point clouds are back-projected with the wrong focal length and centre; moves F-Score by points",
               "monodepth_benchmark `api/data/export_kitti_targets.py` (`Ks.append(cam2cam[f'K_0{cam}'])`), "
               "the export behind slowtv_monodepth `api/data/export_gt/export_all.sh`"),
    Difference("kitti_eigen_depth", "KITTI Eigen depth of a velodyne point (convert)",
               "the velodyne's forward distance x (`use_velo_depth`), as Eigen, Garg and monodepth2's export",
               "the camera z of the projected point",
               "x is measured from the velodyne, about 0.27 m behind the cameras, so every target is about 0.27 m too "
               "far (the error Eigen-benchmark's improved ground truth removes)",
               "monodepth_benchmark `api/data/export_kitti_targets.py` (`use_velo_depth = split == 'eigen'`), "
               "slowtv_monodepth `src/devkits/kitti_raw.py` `project_velo`"),
    Difference("kitti_eigen_zbuffer", "KITTI Eigen points that share a pixel (convert)",
               "the last point in the file wins, then each group of the index `y*(W-1)+x-1` writes its nearest "
               "depth at its first point's pixel (the index also joins a row's last column to the next row's first)",
               "the nearest return wins at each pixel",
               "far points seen through near ones stay in the ground truth where the index groups two pixels; the "
               "Garg crop removes the edge columns where that happens",
               "slowtv_monodepth `src/devkits/kitti_raw.py` `points2depth`, monodepth2 `kitti_utils.py` `sub2ind`"),
    Difference("kitti_calib", "KITTI Eigen calibration arithmetic (convert)",
               "`calib_*.txt` parsed as float32 and `[R|T]` built in float32, the products in float64",
               "float64 throughout",
               "in float64 about one velodyne point in 27,000 rounds into the next pixel (60 of 1.6 million random "
               "returns with the 2011_09_26 calibration), so those pixels differ from the authors' ground truth",
               "slowtv_monodepth `src/devkits/kitti_raw.py` `load_dict`, `load_calib`, `src/tools/geometry.py` "
               "`T_from_Rt`"),
    Difference("nyud_crop", "NYUD-v2 crop (score)",
               "the Eigen crop (rows 0.408-0.992 H, cols 0.036-0.964 W)",
               "the NYUD border crop (rows 45:471, cols 41:601 at 480x640)",
               "the evaluator swaps its two crop flags, so `use_nyud_crop: True` applies the Eigen crop",
               "slowtv_monodepth `src/core/evaluator.py` `get_mask` with `cfg/eval/nyud.yaml`"),
    Difference("nyud_images", "NYUD-v2 image set (convert)",
               "item i is the labelled frame `testNdx - 2` (0-based; `testNdx = 1` wraps to the last frame)",
               "item i is the labelled frame `testNdx - 1` (0-based)",
               "the export decrements the index twice (`i -= 1`, then `data[...][i-1]`): mostly training frames",
               "slowtv_monodepth `api/data/preprocess/export_nyud.py` `export_split`"),
    Difference("cloud_stride", "point-cloud query points (score)",
               "every second point of each cloud is queried (`pts[::2]`) against the other, full cloud",
               "every point is queried",
               "F-Score, precision, recall and chamfer are computed on half the points",
               "slowtv_monodepth `src/core/metrics.py` `_chamfer_dist`"),
    Difference("f_score", "F-Score formula (score)",
               "`2PR / (P + R + 1e-5)`, 0 when P and R are both below 1e-3; distances cast to float32",
               "`2PR / (P + R)`, 0 when P + R = 0; float64 distances",
               "the epsilon lowers a perfect F-Score to 99.9995",
               "slowtv_monodepth `src/core/metrics.py` `_metrics_pts`, `_chamfer_dist`"),
    Difference("lsqr", "least-squares alignment (score)",
               "raw 2x2 normal equations on float32 sums; degenerate only when det <= 0, then scale = shift = 0; "
               "a negative scale is applied as fitted",
               "centred float64 least squares; a (numerically) constant prediction or a scale <= 0 is degenerate, "
               "then scale = shift = 0",
               "both score a degenerate fit the authors' way (the prediction collapses to min_depth) and flag it in "
               "the metrics JSON; `--fallback median` is opt-in",
               "slowtv_monodepth `src/core/evaluator.py` `_align_lsqr`, `scale`"),
    Difference("edge_align", "alignment of the SYNS-Patches edge metrics (score)",
               "refitted on the edge pixels alone (a second evaluator pass with the edge mask)",
               "the image's own alignment, fitted on all valid pixels",
               "the `*_edges` metrics and EdgeAcc/EdgeComp then score a different depth map than the main metrics",
               "slowtv_monodepth `src/core/evaluator.py` `run` (second `_run` with `edges`)"),
    Difference("dir_pixels", "DirAcc, Dir(-), Dir(+) (score)",
               "over all H x W pixels, invalid ones included (no depth counts as nearer than 10 m)",
               "over the valid pixels",
               "the share of invalid pixels dilutes the directional accuracy",
               "slowtv_monodepth `src/core/metrics.py` `metrics_ibims`"),
    Difference("mannequin_K", "Mannequin Challenge intrinsics (convert)",
               "K is taken as calibrated at 1080x1920 and rescaled to the depth map",
               "K is rescaled from the size its `calibration.txt` gives (`y1 - y0 + 1` x `x1 - x0 + 1`)",
               "the same when the frames are 1080x1920 and calibrated in full; otherwise the point clouds differ",
               "slowtv_monodepth `api/data/export_gt/mannequin.py` (`resize_K(..., shape=MannequinDataset.SHAPE)`), "
               "`src/datasets/mannequin.py` (`SHAPE = 1080, 1920`)"),
    Difference("ddad_projection", "DDAD LiDAR projection (convert)",
               "pixel = truncated projection, and where points share a pixel the last one in the file wins",
               "pixel = rounded projection, and the nearest point wins (z-buffer)",
               "DGP's renderer truncates and keeps occluded points at depth edges",
               "slowtv_monodepth `src/devkits/ddad.py` (`generate_depth_from_datum='lidar'`) -> TRI-ML dgp "
               "`dgp/utils/camera.py` `generate_depth_map`"),
    Difference("table_rank", "table mean rank (table)",
               "the mean rank counts the improvement column (MT %) as one more metric column",
               "the mean rank is over the metric columns only",
               "rank is computed after the improvement column is inserted",
               "slowtv_monodepth `api/eval/generate_tables.py` `add_multitask_metrics`"),
)

# Where the authors' KITTI Eigen evaluation (and so ``kbr``) differs from monodepth2's ``evaluate_depth.py``, the
# protocol most self-supervised papers report. Neither protocol changes these; the options that reproduce
# monodepth2's numbers are named.
MONODEPTH2: tuple[tuple[str, str], ...] = (
    ("alignment", "the authors fit scale and shift by least squares in disparity (`--align lsqr`, the default); "
                  "monodepth2 scales each image by the median ratio (`--align median`), or by 5.4 for stereo "
                  "models (`--align 5.4`)"),
    ("units", "our abs_rel, log_rmse and delta are x100 monodepth2's (percent, 100 log); rmse is the same"),
    ("sq_rel", "our sq_rel is the benchmark's mean((p-t)^2/t^2) in %; monodepth2's is mean((p-t)^2/t) in metres "
               "(our sq_rel_eigen), the one the authors' kitti_eigen results hold (their eigen metric set only)"),
    ("camera", "the authors project each line's camera (l = 2, r = 3); monodepth2 always camera 2 (the Eigen test "
               "lines are all `l`, so the targets are the same)"),
    ("valid pixels", "the authors also drop pixels whose prediction is not positive; monodepth2 keeps them"),
    ("input", "the authors resize the image with PIL bilinear to 192x640; monodepth2 with PIL's antialias filter"),
    ("point clouds", "the authors add F-Score and chamfer (Eigen's K_02 back-projection under kbr); monodepth2 has "
                     "none"),
)


def check_protocol(name: str) -> str:
    """Return ``name`` if it is a protocol, else raise ``ValueError`` naming the choices."""
    if name not in PROTOCOLS:
        raise ValueError(f"--protocol {name!r}: choose {' or '.join(PROTOCOLS)}")
    return name
