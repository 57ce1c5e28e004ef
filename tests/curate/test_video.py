"""Frame sampling on real H.264 files: every kept image must be the source frame displayed at its tick."""

import random
from bisect import bisect_right
from fractions import Fraction

import av
import pytest

from kbr.curate.sampling import exact, grid_window, kept_blocks
from kbr.curate.video import VideoError, duration, probe, sample_displayed
from kbr.eval.synth.clips import read_code, render_video


def expected_source(pts: list[Fraction], t: Fraction) -> int:
    """The displayed-frame rule, written independently: the last frame with pts <= t."""
    return bisect_right(pts, t) - 1


def sampled(path, blocks, **kw):
    return [(tick.frame, read_code(fr.to_ndarray(format="rgb24")), t) for tick, t, fr in
            sample_displayed(path, blocks, **kw)]


@pytest.mark.parametrize("fps", [25, 30, "29.97", 60])
def test_displayed_frame_rule_cfr(tmp_path, fps):
    r = render_video(tmp_path / "v.mp4", fps=float(fps) if fps == "29.97" else fps, duration_s=30, gop=48)
    rate = Fraction(30000, 1001) if fps == "29.97" else Fraction(fps)
    pts = [i / rate for i in range(len(r.pts_s))]
    window = grid_window(duration(r.path), exact(2), exact(3), Fraction(10))
    blocks = kept_blocks(window, Fraction(10), 20, 60)
    got = sampled(r.path, blocks, min_seek_gap_s=1)
    want_frames = [k for k in window if (k - window.start) % 60 < 20]
    assert [g[0] for g in got] == want_frames
    assert [g[1] for g in got] == [expected_source(pts, Fraction(k, 10)) for k in want_frames]
    if fps == 25:  # t = k/10 -> source floor(2.5 k): 20 -> 50, 21 -> 52 (52.5 rounds down), ...
        assert [g[1] for g in got[:3]] == [50, 52, 55]
    # the stored time is the source frame's own timestamp, never later than the tick
    assert all(t <= Fraction(k, 10) < t + 1 / rate for k, _, t in got)


def test_variable_frame_rate(tmp_path):
    rng = random.Random(3)
    times = [0.0]
    while times[-1] < 25:
        times.append(times[-1] + rng.choice([0.011, 0.033, 0.04, 0.1, 0.2, 0.45]))
    r = render_video(tmp_path / "vfr.mp4", pts_s=times, gop=20)
    pts = [Fraction(round(t * 90000), 90000) for t in times]
    window = grid_window(duration(r.path), exact(1), exact(1), Fraction(10))
    got = sampled(r.path, kept_blocks(window, Fraction(10), 30, 70), min_seek_gap_s=1)
    assert got and [g[1] for g in got] == [expected_source(pts, Fraction(k, 10)) for k, _, _ in got]


def test_seeking_gives_the_same_frames_as_decoding_everything(tmp_path):
    r = render_video(tmp_path / "v.mp4", fps=30, duration_s=40, gop=90)
    blocks = kept_blocks(grid_window(duration(r.path), exact(7), exact(1), Fraction(10)), Fraction(10), 15, 80)
    assert sampled(r.path, blocks, seek=True, min_seek_gap_s=0.5) == sampled(r.path, blocks, seek=False)


def test_probe_and_corrupt_files(tmp_path):
    r = render_video(tmp_path / "v.mp4", fps=25, duration_s=4, size=(96, 64))
    p = probe(r.path)
    assert (p.width, p.height, p.vcodec, p.fps) == (96, 64, "h264", 25.0) and p.duration_s == pytest.approx(4.0)
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video" * 100)
    with pytest.raises(VideoError, match="cannot open bad.mp4"):
        probe(bad)


def test_truncated_file_is_an_error_not_short_output(tmp_path):
    r = render_video(tmp_path / "v.mp4", fps=25, duration_s=20, gop=25)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(r.path.read_bytes()[: r.path.stat().st_size // 2])  # faststart: header intact, data cut
    blocks = kept_blocks(grid_window(duration(cut), exact(0), exact(0), Fraction(10)), Fraction(10), 10, 10)
    with pytest.raises(VideoError, match="truncated|no frame decodes"):
        sampled(cut, blocks)


@pytest.mark.parametrize("threads", [False, True])
def test_a_packet_that_fails_gives_every_frame_decoded_before_it(tmp_path, threads):
    """A cut file's last packet fails in FFmpeg: the frames decoded before it (up to 16 held back for
    reordering) are still given, so every tick up to the cut is sampled and a cut within the tolerance is ok."""
    from kbr.eval.synth.clips import truncate

    r = render_video(tmp_path / "v.mp4", fps=30, duration_s=12, gop=30, seed=2)
    cut = truncate(r.path, tmp_path / "cut.mp4", 0.96)
    decoded = []
    with av.open(str(cut)) as c:  # plain PyAV: where decoding of the cut file really stops
        try:
            for f in c.decode(c.streams.video[0]):
                decoded.append(read_code(f.to_ndarray(format="rgb24")))
        except av.error.FFmpegError:
            pass
    last = max(decoded)
    assert 10 * 30 < last < 12 * 30 - 1, last
    tolerance = 12 - (last + 1) / 30 + 0.3  # the cut is within it
    window = grid_window(duration(cut), exact(0), exact(0), Fraction(10))
    blocks = kept_blocks(window, Fraction(10), 200, 200)
    got = sampled(cut, blocks, threads=threads, truncation_tolerance_s=tolerance)
    assert len(got) == 120 and [g[1] for g in got] == [min(3 * k, last) for k in range(120)]  # (then the last)
    with pytest.raises(VideoError, match=rf"truncated: decoding stops at {last / 30:.2f} s of 12.00 s") as e:
        sampled(cut, blocks, threads=threads, truncation_tolerance_s=0.1)
    assert threads or "(decoding failed after" in str(e.value)  # (frame threads do not raise FFmpeg's error)
