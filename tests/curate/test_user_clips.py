"""What a user sees curating their own clips: the libraries' warnings kept out of the progress (in the run's log
file unless ``-v``), and the default CribsTV camera with square pixels for footage of any shape."""

from __future__ import annotations

import subprocess
import sys

import pytest

from kbr.curate.intrinsics.resolve import default_k
from kbr.eval.synth.clips import damage, remux, render_clip, render_video
from tests.helpers import REPO, write_manifest


@pytest.mark.parametrize("size, k", [((1280, 720), (650.0, 650.0, 640.0, 360.0)),
                                     ((720, 528), (365.625, 365.625, 360.0, 264.0)),
                                     ((720, 1280), (650.0, 650.0, 360.0, 640.0)),
                                     ((640, 480), (325.0, 325.0, 320.0, 240.0))])
def test_the_default_cribstv_camera_has_square_pixels(size, k):
    assert default_k("cribstv", *size) == (*k, "default")
    assert default_k("slowtv", *size) == (None,) * 5


def test_library_warnings_go_to_the_log_unless_verbose(tmp_path):
    """PySceneDetect's ``Timestamps went backwards`` (a B-frame clip remuxed with pts = dts) is in
    report/curate.log, not on stderr; with -v it is on stderr too."""
    clip = render_clip(tmp_path / "b.mp4", fps=25, duration_s=6, size=(320, 180), bframes=2, detail=True).path
    broken = remux(clip, tmp_path / "broken.mp4", pts_from_dts=True)
    manifest = write_manifest(tmp_path / "cribstv_own.csv", [{"video_id": "own", "path": str(broken),
                                                             "category": "indoor"}])
    for flags, root in (([], tmp_path / "quiet"), (["-v"], tmp_path / "loud")):
        res = subprocess.run([sys.executable, "-m", "kbr.curate", "all", str(manifest), "--root", str(root),
                              "--static-px", "0", *flags], cwd=REPO, capture_output=True, text=True, timeout=300)
        assert res.returncode in (0, 1) and "Traceback" not in res.stderr, res.stderr[-3000:]
        log = (root / "cribstv_own" / "report" / "curate.log").read_text()
        assert "Timestamps went backwards" in log, log
        assert ("Timestamps went backwards" in res.stderr) == bool(flags), res.stderr[-3000:]


def test_ffmpeg_messages_go_to_the_log_unless_verbose(tmp_path):
    """FFmpeg's own errors on a damaged H.264 clip (``[h264 @ 0x...] Invalid NAL unit size``), which FFmpeg prints on
    descriptor 2 itself, are in report/curate.log and not between the progress bars; with -v they are on stderr."""
    src = render_video(tmp_path / "src.mp4", fps=25, duration_s=8, gop=50, size=(320, 180)).path
    bad = damage(src, tmp_path / "dm.mp4", at=0.5, n_bytes=3000)
    manifest = write_manifest(tmp_path / "slowtv_dm.csv", [{"video_id": "dm", "path": str(bad),
                                                           "category": "natural"}])
    for flags, root in (([], tmp_path / "quiet"), (["-v"], tmp_path / "loud")):
        res = subprocess.run([sys.executable, "-m", "kbr.curate", "all", str(manifest), "--root", str(root),
                              "--trim-s", "0", "--keep", "10", "--every", "20", *flags], cwd=REPO,
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr[-3000:]
        assert "dm: corrupt" in res.stderr  # the progress and the summary stay on the terminal
        log = root / "slowtv_dm" / "report" / "curate.log"
        logged = log.read_text() if log.exists() else ""
        assert ("[h264 @ 0x" in logged) != bool(flags), logged
        assert ("[h264 @ 0x" in res.stderr) == bool(flags), res.stderr[-3000:]


def test_a_run_with_stderr_closed_still_curates(tmp_path):
    """``2>&-`` (a job started with no stderr): nothing to point at the log, so FFmpeg's messages are dropped and the
    run goes on, exit 0, index written."""
    import shlex

    clip = render_video(tmp_path / "c.mp4", fps=25, duration_s=4, gop=25).path
    manifest = write_manifest(tmp_path / "slowtv_c.csv", [{"video_id": "c", "path": str(clip), "category": "natural"}])
    cmd = shlex.join([sys.executable, "-m", "kbr.curate", "all", str(manifest), "--root", str(tmp_path / "d"),
                      "--trim-s", "0", "--keep", "10", "--every", "20", "--split-gap", "1"])
    res = subprocess.run(["sh", "-c", f"{cmd} 2>&-"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:]
    assert (tmp_path / "d" / "slowtv_c" / "index" / "frames.parquet").exists()


def test_verify_repair_logs_ffmpeg_messages(tmp_path):
    """``verify --repair`` re-extracts a video as ``all`` does, so FFmpeg's messages on a clip with a damaged
    stretch (still ``ok``: ``[h264 @ 0x...]``) go to report/curate.log there too, not to the terminal."""
    src = render_video(tmp_path / "src.mp4", fps=25, duration_s=8, gop=50, size=(320, 180)).path
    bad = damage(src, tmp_path / "dm.mp4", at=0.3, n_bytes=300)
    manifest = write_manifest(tmp_path / "slowtv_dm.csv", [{"video_id": "dm", "path": str(bad),
                                                           "category": "natural"}])
    kbr = [sys.executable, "-m", "kbr.curate"]
    res = subprocess.run([*kbr, "all", str(manifest), "--root", str(tmp_path / "d"), "--trim-s", "0", "--keep", "10",
                          "--every", "20", "--split-gap", "1"], cwd=REPO, capture_output=True, text=True, timeout=300)
    data = tmp_path / "d" / "slowtv_dm"
    assert res.returncode == 0, res.stderr[-3000:]
    log = data / "report" / "curate.log"
    assert "[h264 @ 0x" in log.read_text()  # the fixture makes FFmpeg speak
    log.unlink()
    image = sorted((data / "frames" / "dm").rglob("*.jpg"))[3]
    image.write_bytes(image.read_bytes()[:200])  # a cut image: verify marks the video, --repair redoes it
    res = subprocess.run([*kbr, "verify", str(data), "--repair"], cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0 and "dm: repaired" in res.stdout, res.stdout + res.stderr
    assert "[h264 @ 0x" not in res.stdout + res.stderr
    assert "[h264 @ 0x" in (log.read_text() if log.exists() else ""), "FFmpeg's messages were not logged"
