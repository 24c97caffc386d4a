"""Camera frames on the autopilot clock: a video file + ``frames.csv``, or a folder of images.

Time base (``docs/conventions.md``): ``frames.csv`` has the header ``frame_index,t_s``; ``t_s`` is
each frame's **capture time on the camera's clock** in seconds and ``frame_index`` is the frame's
0-based position in the video's decode order (for an image folder: in the folder's sorted file
order; a ``file,t_s`` table naming the images is accepted too). ``video_offset_s`` (``--video-offset
S``) is *camera clock minus autopilot clock*, so every yielded frame carries

    t_autopilot_s = t_camera_s - video_offset_s

Frames are **streamed**: one decoded image at a time, never the whole video in memory. Frames not
selected by the rate decimation (:func:`select_by_rate`) are skipped with ``VideoCapture.grab()``
(no colour conversion, no copy).

Damage never crashes the reader: a frame that cannot be decoded (or has another size than the
camera expects) is counted as *unreadable* and, on request, yielded as an :class:`UnreadableFrame`
placeholder so the caller can record it; rows of ``frames.csv`` past the end of the video are
counted as *missing*; video frames without a row are *untimed* (skipped). A failure is only called
"unreadable" once a later frame decodes again; a run of failures at the end is the end of the video.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import InputError
from fusion.types import CameraFrame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MAX_CONSECUTIVE_FAILURES = 30
"""Failed decodes in a row after which a video of unknown length is taken to have ended."""
_RATE_EPS = 1e-6


@dataclass(frozen=True, slots=True)
class UnreadableFrame:
    """A timed frame that could not be read (``t_s`` on the autopilot clock), with why."""

    t_s: float
    frame_index: int
    detail: str


@dataclass(frozen=True, slots=True, eq=False)
class FrameTimes:
    """Capture times of timed frames: ``frame_index`` (strictly increasing) -> ``t_camera_s``.

    ``files`` holds the image names of a ``file,t_s`` table (empty for ``frame_index,t_s``).
    """

    frame_index: NDArray[np.int64]
    t_camera_s: NDArray[np.float64]
    source: str
    files: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.frame_index.size)


@dataclass(frozen=True, slots=True)
class FrameReport:
    """What a frame source read: counts of frames by fate (see the module docstring)."""

    source: str
    timed: int = 0
    selected: int = 0
    delivered: int = 0
    unreadable: int = 0
    missing: int = 0
    untimed: int = 0
    first_unreadable: tuple[int, ...] = ()

    @property
    def warnings(self) -> tuple[str, ...]:
        out = []
        if self.unreadable:
            shown = ", ".join(str(i) for i in self.first_unreadable)
            out.append(f"{self.source}: {self.unreadable} unreadable frame(s) skipped "
                       f"(first indices {shown})")
        if self.missing:
            out.append(f"{self.source}: {self.missing} frame(s) listed in the frame times are "
                       "past the end of the video")
        if self.untimed:
            out.append(f"{self.source}: {self.untimed} video frame(s) have no capture time "
                       "and were skipped")
        return tuple(out)

    def summary(self) -> str:
        return (f"{self.source}: {self.timed} timed frames, {self.selected} selected, "
                f"{self.delivered} read, {self.unreadable} unreadable, {self.missing} missing, "
                f"{self.untimed} untimed")


@dataclass(slots=True)
class _Counts:
    source: str
    timed: int
    selected: int = 0
    delivered: int = 0
    unreadable: int = 0
    missing: int = 0
    untimed: int = 0
    first_unreadable: list[int] = field(default_factory=list)

    def bad(self, index: int) -> None:
        self.unreadable += 1
        if len(self.first_unreadable) < 10:
            self.first_unreadable.append(index)

    def freeze(self) -> FrameReport:
        return FrameReport(self.source, self.timed, self.selected, self.delivered,
                           self.unreadable, self.missing, self.untimed,
                           tuple(self.first_unreadable))


class FrameSource(Protocol):
    """Anything that streams timed :class:`~fusion.types.CameraFrame` objects in time order."""

    source: str
    times: FrameTimes
    video_offset_s: float

    def frames(self, rate_hz: float = 0.0, include_unreadable: bool = False
               ) -> Iterator[CameraFrame | UnreadableFrame]:
        """Frames (autopilot ``t_s``) selected by ``rate_hz`` (0: all), in capture order."""
        ...

    @property
    def report(self) -> FrameReport:
        """Counts so far (complete once :meth:`frames` is exhausted)."""
        ...


# --------------------------------------------------------------------------------------------------
# Frame times
# --------------------------------------------------------------------------------------------------


def read_frame_times(path: str | Path) -> FrameTimes:
    """Parse ``frame_index,t_s`` (or ``file,t_s``) CSV; one-line InputError naming file and line.

    Indices must be non-negative and strictly increasing, times finite and strictly increasing.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(f"{p}: cannot read frame times ({exc.strerror})") from None
    rows = list(csv.reader(line for line in text.splitlines() if line.strip()))
    if not rows:
        raise InputError(f"{p}: frame times file is empty")
    header = [h.strip().lower() for h in rows[0]]
    if "t_s" not in header or not ({"frame_index", "file"} & set(header)):
        raise InputError(f"{p}: header must be 'frame_index,t_s' or 'file,t_s' (got {rows[0]})")
    it, ix = header.index("t_s"), header.index("frame_index") if "frame_index" in header else -1
    jf = header.index("file") if "file" in header else -1
    idx: list[int] = []
    ts: list[float] = []
    files: list[str] = []
    for n, row in enumerate(rows[1:], start=2):
        try:
            t = float(row[it])
            i = int(row[ix]) if ix >= 0 else n - 2
            name = row[jf].strip() if jf >= 0 else ""
        except (ValueError, IndexError):
            raise InputError(f"{p}:{n}: malformed row {row}") from None
        if not math.isfinite(t):
            raise InputError(f"{p}:{n}: time {row[it]!r} is not finite")
        if i < 0 or (idx and i <= idx[-1]):
            raise InputError(f"{p}:{n}: frame_index {i} is not increasing")
        if ts and t <= ts[-1]:
            raise InputError(f"{p}:{n}: time {t} s is not after the previous frame ({ts[-1]} s)")
        idx.append(i)
        ts.append(t)
        files.append(name)
    if not idx:
        raise InputError(f"{p}: no frame times listed")
    return FrameTimes(np.array(idx, dtype=np.int64), np.array(ts, dtype=float), str(p),
                      tuple(files) if jf >= 0 else ())


def select_by_rate(t_s: NDArray[np.float64], rate_hz: float) -> NDArray[np.bool_]:
    """Keep the first frame of every ``1 / rate_hz`` bin from the first frame on (0: keep all).

    Deterministic and independent of how the frames are read; a 30 Hz video at 5 Hz keeps every
    sixth frame, a 2 Hz video at 5 Hz keeps every frame.
    """
    t = np.asarray(t_s, dtype=float)
    if not (rate_hz >= 0.0 and math.isfinite(rate_hz)):
        raise InputError(f"frame rate {rate_hz} Hz must be a finite number >= 0")
    if rate_hz == 0.0 or t.size == 0:
        return np.ones(t.shape, dtype=bool)
    bins = np.floor((t - t[0]) * rate_hz + _RATE_EPS).astype(np.int64)
    keep = np.ones(t.shape, dtype=bool)
    keep[1:] = bins[1:] != bins[:-1]
    return keep


def _check_offset(video_offset_s: float) -> float:
    if not math.isfinite(video_offset_s):
        raise InputError(f"--video-offset {video_offset_s} s must be finite")
    return float(video_offset_s)


def _size_problem(image: NDArray[Any], expected: tuple[int, int] | None) -> str:
    if expected is None or (image.shape[1], image.shape[0]) == tuple(expected):
        return ""
    return f"size {image.shape[1]}x{image.shape[0]}, camera expects {expected[0]}x{expected[1]}"


# --------------------------------------------------------------------------------------------------
# Video file
# --------------------------------------------------------------------------------------------------


class VideoFileSource:
    """A video file (anything OpenCV's FFmpeg backend decodes) with its frame-times table.

    ``expected_size`` ``(width, height)``: frames of another size count as unreadable.
    """

    def __init__(self, video: str | Path, frame_times: str | Path | FrameTimes,
                 video_offset_s: float = 0.0, expected_size: tuple[int, int] | None = None) -> None:
        self.path = Path(video)
        if not self.path.is_file():
            raise InputError(f"{self.path}: video file not found")
        self.source = str(self.path)
        self.times = (frame_times if isinstance(frame_times, FrameTimes)
                      else read_frame_times(frame_times))
        self.video_offset_s = _check_offset(video_offset_s)
        self.expected_size = expected_size
        self._counts = _Counts(self.source, len(self.times))
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise InputError(f"{self.path}: OpenCV cannot open this video (truncated or "
                                 "unsupported format)")
            self.reported_frame_count = int(max(cap.get(cv2.CAP_PROP_FRAME_COUNT), 0))
        finally:
            cap.release()

    @property
    def report(self) -> FrameReport:
        return self._counts.freeze()

    def frames(self, rate_hz: float = 0.0, include_unreadable: bool = False
               ) -> Iterator[CameraFrame | UnreadableFrame]:
        keep = select_by_rate(self.times.t_camera_s, rate_hz)
        wanted = {int(i): float(t) - self.video_offset_s
                  for i, t, k in zip(self.times.frame_index, self.times.t_camera_s, keep, strict=True)
                  if k}
        timed = {int(i) for i in self.times.frame_index}
        last_timed = int(self.times.frame_index[-1])
        self._counts = counts = _Counts(self.source, len(self.times), selected=len(wanted))
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(f"{self.path}: OpenCV cannot open this video")
        pending: list[UnreadableFrame] = []  # failures not yet known to be mid-video
        failures_in_row = 0
        index = last_ok = -1
        try:
            while True:
                index += 1
                if index > last_timed and not pending:
                    # past the last timed frame: count the rest of the video as untimed cheaply
                    if self.reported_frame_count > index:
                        counts.untimed += self.reported_frame_count - index
                    break
                want = index in wanted
                if want:
                    ok, image = cap.read()
                    ok = ok and image is not None and image.size > 0
                else:
                    ok, image = cap.grab(), None
                if not ok:
                    failures_in_row += 1
                    if want:
                        pending.append(UnreadableFrame(wanted[index], index,
                                                       "frame could not be decoded"))
                    if self._ended(index, failures_in_row):
                        break
                    continue
                failures_in_row, last_ok = 0, index
                for bad in pending:  # a later frame decoded: earlier failures were mid-video
                    counts.bad(bad.frame_index)
                    if include_unreadable:
                        yield bad
                pending.clear()
                if index not in timed:
                    counts.untimed += 1
                    continue
                if not want:
                    continue
                assert image is not None
                frame_or_bad = _frame(image, wanted[index], index, self.expected_size)
                if isinstance(frame_or_bad, UnreadableFrame):
                    counts.bad(index)
                    if include_unreadable:
                        yield frame_or_bad
                    continue
                counts.delivered += 1
                yield frame_or_bad
        finally:
            cap.release()
        counts.missing += sum(1 for i in wanted if i > last_ok)

    def _ended(self, index: int, failures_in_row: int) -> bool:
        if self.reported_frame_count > 0:
            return index + 1 >= self.reported_frame_count
        return failures_in_row >= MAX_CONSECUTIVE_FAILURES


def _frame(image: NDArray[Any], t_s: float, index: int,
           expected: tuple[int, int] | None) -> CameraFrame | UnreadableFrame:
    problem = _size_problem(image, expected)
    if problem:
        return UnreadableFrame(t_s, index, problem)
    if image.dtype != np.uint8:
        return UnreadableFrame(t_s, index, f"pixel type {image.dtype}, expected uint8")
    return CameraFrame(t_s, image, index)


# --------------------------------------------------------------------------------------------------
# Image folder
# --------------------------------------------------------------------------------------------------


class ImageFolderSource:
    """A folder of images (sorted by file name) with capture times.

    ``frame_times`` defaults to ``folder/frames.csv``; a ``frame_index,t_s`` table indexes the
    sorted image list, a ``file,t_s`` table names the images (which need not all be listed).
    """

    def __init__(self, folder: str | Path, frame_times: str | Path | FrameTimes | None = None,
                 video_offset_s: float = 0.0, expected_size: tuple[int, int] | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"{self.folder}: image folder not found")
        self.source = str(self.folder)
        self.images = sorted(p.name for p in self.folder.iterdir()
                             if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not self.images:
            raise InputError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        if frame_times is None:
            frame_times = self.folder / "frames.csv"
            if not frame_times.is_file():
                raise InputError(f"{self.folder}: no frames.csv with the images' capture times "
                                 "(give --frame-times CSV)")
        times = (frame_times if isinstance(frame_times, FrameTimes)
                 else read_frame_times(frame_times))
        if times.files:
            position = {name: k for k, name in enumerate(self.images)}
            unknown = [f for f in times.files if f not in position]
            if unknown:
                raise InputError(f"{times.source}: image {unknown[0]!r} is not in {self.folder}")
            order = np.array([position[f] for f in times.files], dtype=np.int64)
            if np.any(np.diff(order) <= 0):
                raise InputError(f"{times.source}: images must be listed in file-name order")
            times = FrameTimes(order, times.t_camera_s, times.source)
        elif int(times.frame_index[-1]) >= len(self.images):
            raise InputError(f"{times.source}: frame_index {int(times.frame_index[-1])} but "
                             f"{self.folder} holds only {len(self.images)} images")
        self.times = times
        self.video_offset_s = _check_offset(video_offset_s)
        self.expected_size = expected_size
        self._counts = _Counts(self.source, len(self.times))

    @property
    def report(self) -> FrameReport:
        return self._counts.freeze()

    def frames(self, rate_hz: float = 0.0, include_unreadable: bool = False
               ) -> Iterator[CameraFrame | UnreadableFrame]:
        keep = select_by_rate(self.times.t_camera_s, rate_hz)
        self._counts = counts = _Counts(self.source, len(self.times), selected=int(keep.sum()),
                                        untimed=len(self.images) - len(self.times))
        for i, t_cam, k in zip(self.times.frame_index, self.times.t_camera_s, keep, strict=True):
            if not k:
                continue
            index, t_s = int(i), float(t_cam) - self.video_offset_s
            image = cv2.imread(str(self.folder / self.images[index]), cv2.IMREAD_COLOR)
            result: CameraFrame | UnreadableFrame
            if image is None or image.size == 0:
                result = UnreadableFrame(t_s, index, f"{self.images[index]} cannot be decoded")
            else:
                result = _frame(image, t_s, index, self.expected_size)
            if isinstance(result, UnreadableFrame):
                counts.bad(index)
                if include_unreadable:
                    yield result
                continue
            counts.delivered += 1
            yield result


def open_frame_source(path: str | Path, frame_times: str | Path | None = None,
                      video_offset_s: float = 0.0,
                      expected_size: tuple[int, int] | None = None
                      ) -> VideoFileSource | ImageFolderSource:
    """A video file (needs ``frame_times``) or an image folder, as a :class:`FrameSource`."""
    p = Path(path)
    if p.is_dir():
        return ImageFolderSource(p, frame_times, video_offset_s, expected_size)
    if frame_times is None:
        raise InputError(f"{p}: a video needs its frame times (--frame-times CSV with "
                         "frame_index,t_s)")
    return VideoFileSource(p, frame_times, video_offset_s, expected_size)
