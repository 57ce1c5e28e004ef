"""Video probing and timestamp-exact frame sampling with PyAV (its bundled FFmpeg; no ffmpeg binary needed).

Sampling rule: the image kept for a grid tick at time ``t`` is the source frame *displayed* at ``t``,
that is the last decoded frame whose presentation time is ``<= t`` (times are measured from the
stream's start time, with exact rational arithmetic). This is what a player shows at ``t`` and it holds
unchanged for 25, 29.97, 30 and 60 FPS and for variable frame rates, because only timestamps are used.
(ffmpeg's ``fps`` filter instead picks the frame *nearest* the tick, and ``-r 10`` emits duplicated
frames at the start.) Long stretches with no kept tick (the trims, the 150 skipped frames of every 250)
are skipped by seeking to the keyframe before the next kept tick instead of decoding through them.

Real files bend these rules in three ways, handled here:

- *start offsets*: the first frame that decodes may come after the stream's start time (AVI, B-frames,
  a stream cut between keyframes); before it, the frame shown is the first one;
- *broken timestamps*: some muxers write pts = dts for B-frame video, so decoder output (which is display
  order) has times that go back and forth. Output times are repaired by giving the i-th frame out of the
  decoder the i-th smallest timestamp (within a window of `REORDER_WINDOW` frames, more than H.264's
  deepest reordering); for a stream whose times increase this changes nothing. A time that goes back by
  more than the window is not reordering and raises VideoError;
- *rotation*: a display matrix (phones) turns the picture; `probe` reports the size as displayed and
  `upright` turns a decoded frame the way a player shows it.

A file whose decoding stops more than `truncation_tolerance_s` before its header duration is truncated
(`sample_displayed` checks the end of the file too, even when no kept tick lies there).
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av

from kbr.curate.sampling import Tick


class VideoError(RuntimeError):
    """A file that cannot be opened or decoded as far as its header claims (``corrupt``)."""


class DecodeError(VideoError):
    """FFmpeg failed on a packet: decoding stops there (the frames decoded before it are all given first)."""


@dataclass(frozen=True)
class Probe:
    """Header facts of a video stream (see `probe`)."""

    duration_s: float
    fps: float
    width: int  # as displayed: a quarter-turn `rotation` swaps the coded width and height
    height: int
    vcodec: str
    rotation: int = 0  # counter-clockwise quarter turns a player applies, in degrees: 0, 90, 180 or 270


REORDER_WINDOW = 16  # frames; H.264 reorders at most 16


def quarter_turns(rotation: float | None) -> int:
    """A display rotation (degrees counter-clockwise, PyAV's ``VideoFrame.rotation``) as 0-3 quarter turns."""
    return round((rotation or 0) / 90) % 4


def upright(frame: av.VideoFrame, *, padded: bool = False):
    """The frame as a PIL image, turned the way a player shows it (its display matrix's rotation).

    The pixels are PyAV's ``to_image()``'s: swscale's conversion to RGB, asked for as ``rgb0`` (RGB and a pad
    byte), which is the layout Pillow keeps an RGB image in, so the image is mapped on the converted plane
    instead of being unpacked from 3 bytes a pixel (``to_image`` copies row by row and then once more while
    holding the GIL; ``Image.fromarray`` of an rgb24 array unpacks every pixel). For 1280x720 H.264 frames the
    conversion and the JPEG encoding cost 3.1 ms a frame this way against 4.7 ms through ``fromarray``, and the
    JPEG files are byte for byte the same (bench/extract.py, tests/curate/test_footage_formats.py).

    Args:
        frame: a decoded frame.
        padded: give the ``RGBX`` image as it is (Pillow's JPEG encoder writes it as the same RGB file); by
            default it is converted to an ``RGB`` image (PNG takes no RGBX).
    """
    from PIL import Image

    rgb = frame.reformat(format="rgb0")
    plane = rgb.planes[0]  # (the image keeps the plane, and so the converted frame, alive)
    img = Image.frombuffer("RGBX", (rgb.width, rgb.height), plane, "raw", "RGBX", plane.line_size, 1)
    turns = quarter_turns(frame.rotation)
    if turns:
        img = img.transpose((None, Image.Transpose.ROTATE_90, Image.Transpose.ROTATE_180,
                             Image.Transpose.ROTATE_270)[turns])
    return img if padded else img.convert("RGB")


def upright_size(frame: av.VideoFrame) -> tuple[int, int]:
    """(width, height) of `upright` (frame)."""
    return (frame.height, frame.width) if quarter_turns(frame.rotation) % 2 else (frame.width, frame.height)


def _duration(container: av.container.InputContainer, stream: av.video.stream.VideoStream) -> Fraction:
    if stream.duration is not None and stream.time_base is not None:
        return stream.duration * stream.time_base
    if container.duration is not None:
        return Fraction(container.duration, av.time_base)
    raise VideoError("no duration in the container or the video stream")


def open_video(path: Path) -> tuple[av.container.InputContainer, av.video.stream.VideoStream]:
    """The open container and its first video stream; raises VideoError when there is none."""
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as e:
        raise VideoError(f"cannot open {path.name}: {e}") from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path.name} has no video stream")
    return container, container.streams.video[0]


def probe(path: Path) -> Probe:
    """Header facts of the first video stream; raises VideoError for an unreadable file."""
    container, stream = open_video(path)
    with container:
        rate = stream.average_rate or stream.guessed_rate or 0
        width, height = stream.codec_context.width, stream.codec_context.height
        turns = _first_rotation(container, stream)
        if turns % 2:
            width, height = height, width
        return Probe(float(_duration(container, stream)), float(rate), width, height, stream.codec_context.name,
                     90 * turns)


def _first_rotation(container: av.container.InputContainer, stream: av.video.stream.VideoStream) -> int:
    """Quarter turns of the first decodable frame's display matrix (0 when none decodes: not probe's call)."""
    try:
        for frame in container.decode(stream):
            return quarter_turns(frame.rotation)
    except av.error.FFmpegError:
        pass
    return 0


def duration(path: Path) -> Fraction:
    """Duration of the first video stream in seconds (the container's when the stream has none)."""
    container, stream = open_video(path)
    with container:
        return _duration(container, stream)


class _Decoder:
    """Decoded frames with their times (s, from the stream start), plus seeking that never overshoots.

    Times are repaired for decoder output that is not in timestamp order (see the module docstring);
    `repaired` tells whether any was; `end` is where the last frame decoded so far stops being shown.
    """

    def __init__(self, path: Path, threads: bool = True):
        self.container, self.stream = open_video(path)
        if threads:
            self.stream.thread_type = "AUTO"
        self.tb = self.stream.time_base
        self.origin = self.stream.start_time or 0
        self.duration = _duration(self.container, self.stream)
        rate = self.stream.average_rate or self.stream.guessed_rate
        self._frame_s = Fraction(1) / Fraction(rate) if rate else Fraction(0)
        self.repaired = False
        self.end = Fraction(0)
        self._used = False

    def frames(self) -> Iterator[tuple[Fraction, av.VideoFrame]]:
        """(time, frame) in decoder output order, times repaired.

        Raises VideoError for timestamps that go back, and DecodeError when FFmpeg fails on a packet, after the
        frames decoded before it (held back for reordering) have been given.
        """
        self._used = True
        times: list[int] = []  # a heap of the buffered frames' timestamps
        queue: deque[av.VideoFrame] = deque()
        last: int | None = None
        try:
            for frame in self.container.decode(self.stream):
                pts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
                if pts is None:
                    continue
                if last is not None and pts < last:
                    raise VideoError(f"timestamps go back from {float((last - self.origin) * self.tb):.2f} s to "
                                     f"{float((pts - self.origin) * self.tb):.2f} s, more than B-frame "
                                     "reordering explains")
                heapq.heappush(times, pts)
                queue.append(frame)
                if len(queue) > REORDER_WINDOW:
                    last = heapq.heappop(times)
                    yield self._out(last, queue.popleft())
        except av.error.FFmpegError as e:
            failed = e
        else:
            failed = None
        while queue:
            yield self._out(heapq.heappop(times), queue.popleft())
        if failed is not None:
            raise DecodeError(f"decoding failed after {float(self.end):.2f} s: {failed}") from None

    def _out(self, pts: int, frame: av.VideoFrame) -> tuple[Fraction, av.VideoFrame]:
        if pts != frame.pts:
            self.repaired = True
        t = (pts - self.origin) * self.tb
        shown = frame.duration * self.tb if frame.duration else self._frame_s
        self.end = max(self.end, t + shown)
        return t, frame

    def seek_before(self, t0: Fraction) -> tuple[Iterator, tuple[Fraction, av.VideoFrame] | None, bool]:
        """Position the decoder so that its first frame is at or before `t0` (None when nothing decodes).

        The third value is True when decoding starts at the stream's start, so that the first frame is
        also the one shown before it.
        """
        back = Fraction(0)
        while True:
            target = max(Fraction(0), t0 - back)
            if target == 0 and not self._used:  # just opened: already at the start
                it = self.frames()
                return it, next(it, None), True
            try:
                self._seek(target)
            except av.error.FFmpegError as e:
                raise VideoError(f"seek to {float(target):.2f} s failed: {e}") from None
            it = self.frames()
            first = next(it, None)
            if target == 0 or (first is not None and first[0] <= t0):
                return it, first, target == 0
            back = back * 2 or Fraction(1)

    def _seek(self, target: Fraction) -> None:
        ts = int(target / self.tb) + self.origin
        try:
            self.container.seek(ts, stream=self.stream, backward=True)
        except av.error.FFmpegError:
            if target != 0:
                raise
            self.container.seek(ts, stream=self.stream, backward=False)  # no keyframe at the start: the first one

    def check_end(self, tolerance_s: float, decoded_to_eof: bool, rest: Iterator | None = None,
                  problem: str = "") -> None:
        """Raise VideoError when decoding stops more than `tolerance_s` before the header duration.

        Args:
            tolerance_s: how much earlier than the header duration decoding may stop.
            decoded_to_eof: the frames decoded so far already ran to the end of the file (or to a DecodeError).
            rest: an iterator of `frames` to run to the end instead of seeking near it.
            problem: why decoding stopped, when it was a DecodeError (said in the error).
        """
        tol = Fraction(tolerance_s)
        if not decoded_to_eof:
            try:
                it = rest if rest is not None else self.seek_before(max(Fraction(0), self.duration - tol))[0]
                for _ in it:
                    pass
            except VideoError as e:
                problem = str(e)
        if self.duration - self.end > tol:  # (a failure within the tolerance of the end is not truncation)
            raise VideoError(f"truncated: decoding stops at {float(self.end):.2f} s of "
                             f"{float(self.duration):.2f} s" + (f" ({problem})" if problem else ""))

    def close(self) -> None:
        self.container.close()


def sample_displayed(path: Path, blocks: list[list[Tick]], *, seek: bool = True, min_seek_gap_s: float = 5.0,
                     truncation_tolerance_s: float = 1.0, threads: bool = True, check_end: bool = True,
                     info: dict | None = None) -> Iterator[tuple[Tick, Fraction, av.VideoFrame]]:
    """Yield (tick, source time, frame) with the frame displayed at each kept tick, in time order.

    The source time is the shown frame's own (repaired) timestamp: at or before the tick, except for
    ticks before the first frame, which show the first frame.

    Args:
        path: the video file.
        blocks: kept ticks grouped in runs (see `curate.sampling.kept_blocks`).
        seek: seek to the keyframe before a run whose start is more than `min_seek_gap_s` past the
            last decoded frame; ``False`` decodes every frame from the start (same output, slower).
        min_seek_gap_s: smallest gap, s, past the last decoded frame worth a seek.
        truncation_tolerance_s: a tick later than the last decodable frame by more than this, or a
            file whose decoding stops more than this before its header duration, is truncated, and
            raises VideoError.
        threads: let FFmpeg decode with frame threads as well (``thread_type="AUTO"``); else PyAV's default,
            slice threads only. The images are the same.
        check_end: after the last tick, make sure the file decodes to (within the tolerance of) its end.
        info: when given, receives ``ts_repaired``: whether any timestamp had to be repaired.
    """
    dec = _Decoder(path, threads)
    try:
        it: Iterator | None = None
        prev: tuple[Fraction, av.VideoFrame] | None = None
        pending: tuple[Fraction, av.VideoFrame] | None = None
        eof = from_start = False
        problem = ""  # a DecodeError that ended decoding: an end of stream, judged by the truncation checks
        for block in blocks:
            t0 = block[0].t
            last_t = pending[0] if pending else prev[0] if prev else None
            if it is None and not seek:
                it, from_start = dec.frames(), True
            elif it is None or (seek and last_t is not None and t0 - last_t > min_seek_gap_s):
                it, pending, from_start = dec.seek_before(t0)
                prev, eof, problem = None, pending is None, ""
            for tick in block:
                while not eof:
                    if pending is None:
                        try:
                            pending = next(it, None)
                        except DecodeError as e:
                            problem = str(e)
                        if pending is None:
                            eof = True
                            break
                    if pending[0] > tick.t and (prev is not None or not from_start):
                        break
                    prev, pending = pending, None  # (before the first frame, the first frame is shown)
                if prev is None:
                    raise VideoError(f"no frame decodes at or before {float(tick.t):.2f} s")
                if eof and tick.t - prev[0] > truncation_tolerance_s:
                    raise VideoError(f"truncated: decoding stops at {float(prev[0]):.2f} s of "
                                     f"{float(dec.duration):.2f} s" + (f" ({problem})" if problem else ""))
                yield tick, prev[0], prev[1]
        if check_end:  # decode on to the end when it is nearer than a seek is worth (as between runs), else seek
            last_t = pending[0] if pending else prev[0] if prev else None
            near = last_t is not None and dec.duration - Fraction(truncation_tolerance_s) - last_t <= min_seek_gap_s
            dec.check_end(truncation_tolerance_s, eof, it if not seek or near else None, problem)
    finally:
        if info is not None:
            info["ts_repaired"] = dec.repaired
        dec.close()
