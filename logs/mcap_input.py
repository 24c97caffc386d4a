"""An MCAP recorded by ``fbnav replay`` read back as replay inputs (``fbnav replay RUN.mcap``).

What a re-replay reads from the recording — only its **input** channels and metadata, never an
output (no navigation solution, fix or diagnostics record is read back):

- telemetry: ``/attitude``, ``/air_data``, ``/gps`` (every sample the first replay read, GPS
  including the ones it ignored after ``gps_denied_from_s``: the new config decides again). The
  JSON records hold every field of the sample dataclasses with Python's exact float repr, so the
  samples are bit-identical to the ones the first replay used;
- frames: ``/camera/image`` (``foxglove.CompressedImage``, JPEG or PNG; ``sequence`` is the frame
  index in the source video), streamed one at a time, plus the frames the first replay could not
  read (``/vision/no_fix`` with reason ``unreadable_frame``) so they are accounted for again;
- metadata: ``camera`` (the camera model TOML), ``inputs`` (the map spec, replaceable with
  ``--map``), ``fbnav`` (the config TOML the recording was made with, the default config of the
  re-replay).

Frame times are already on the autopilot clock (the first replay applied ``--video-offset``);
the frame-rate decimation of the new config is applied again in the stream, with the same rule as
:func:`logs.video.select_by_rate` (first frame of each ``1 / rate`` bin from the first frame).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fusion.config import FbnavConfig, config_from_toml
from fusion.errors import InputError, InvalidSampleError
from fusion.types import AirDataSample, AttitudeSample, CameraFrame, GpsSample
from logs import mcap_io as ch
from logs.export import utc_offset_of
from logs.flight_log import LogReport, TelemetryLog, sorted_unique, stream_stats
from logs.video import FrameReport, UnreadableFrame, _Counts
from vision.camera import CameraModel, camera_from_toml

_RATE_EPS = 1e-6
UNREADABLE = "unreadable_frame"
_SAMPLES: dict[str, tuple[str, type]] = {ch.ATTITUDE: ("ATTITUDE", AttitudeSample),
                                         ch.AIR_DATA: ("VFR_HUD", AirDataSample),
                                         ch.GPS: ("GPS_RAW_INT", GpsSample)}


def is_mcap(path: str | Path) -> bool:
    """True when the file starts with the MCAP magic."""
    try:
        with Path(path).open("rb") as fh:
            return fh.read(8) == ch.MAGIC
    except OSError:
        return False


def _sample(cls: type, record: dict[str, Any]) -> Any:
    names = [f.name for f in dataclasses.fields(cls)]
    return cls(**{n: record[n] for n in names if n in record})


def read_recorded_log(path: str | Path) -> TelemetryLog:
    """The telemetry samples a recording's ``/attitude``, ``/air_data``, ``/gps`` hold.

    A truncated recording is read up to its last complete chunk (with a warning).
    """
    p = Path(path)
    complete = ch.is_complete(p)
    out: dict[str, list[Any]] = {topic: [] for topic in _SAMPLES}
    skip: dict[str, int] = {}
    for m in ch.read_messages(p, list(_SAMPLES), allow_truncated=True):
        name, cls = _SAMPLES[m.topic]
        try:
            out[m.topic].append(_sample(cls, m.decode()))
        except (InvalidSampleError, TypeError, ValueError, KeyError):
            skip[f"{name}: invalid record"] = skip.get(f"{name}: invalid record", 0) + 1
    skips: Counter[str] = Counter(skip)
    streams = {_SAMPLES[t][0]: sorted_unique(v, _SAMPLES[t][0], skips) for t, v in out.items()}
    notes = [] if complete else [f"{p}: recording is incomplete; read up to its last complete "
                                 "chunk"]
    notes += [f"skipped {n} {k}" for k, n in sorted(skips.items())]
    report = LogReport(source=str(p), log_format="mcap",
                       streams={k: stream_stats(v) for k, v in streams.items() if v},
                       skip_reasons=dict(skips), warnings=tuple(notes),
                       stream_sources={_SAMPLES[t][0]: t for t in _SAMPLES},
                       gps_time_source="recorded t_s (boot time)",
                       utc_minus_boot_s=utc_offset_of(ch.read_metadata(p)))
    return TelemetryLog(streams["ATTITUDE"], streams["VFR_HUD"], streams["GPS_RAW_INT"], (),
                        report)


@dataclass(frozen=True, slots=True)
class RecordedSetup:
    """What a recording's metadata says about how it was made (for a re-replay)."""

    camera: CameraModel | None
    map_spec: str
    config: FbnavConfig | None


def read_recorded_setup(path: str | Path) -> RecordedSetup:
    """Camera model, map spec and config from a recording's metadata (each may be absent)."""
    p = Path(path)
    meta = ch.read_metadata(p)
    camera_toml = meta.get("camera", {}).get("toml", "")
    camera = camera_from_toml(camera_toml, f"{p} metadata camera") if camera_toml else None
    config_toml = meta.get("fbnav", {}).get("config_toml", "")
    config = config_from_toml(config_toml, f"{p} metadata fbnav.config_toml") if config_toml \
        else None
    return RecordedSetup(camera, meta.get("inputs", {}).get("map", ""), config)


class McapFrameSource:
    """Frames of a recording's ``/camera/image`` channel, streamed (a :class:`FrameSource`).

    Frames are the images' decoded **luma** (H×W uint8), what the first replay localised (see
    :meth:`logs.replay_run.ReplayRun.record_frame`). :meth:`encoded` gives the stored bytes of
    the frame yielded last, so the replay records them as they are instead of encoding again.
    """

    def __init__(self, path: str | Path, expected_size: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.source = str(self.path)
        self.video_offset_s = 0.0
        self.expected_size = expected_size
        self._counts = _Counts(self.source, 0)
        self._last: tuple[int, bytes, str] | None = None

    @property
    def report(self) -> FrameReport:
        return self._counts.freeze()

    def encoded(self, frame: CameraFrame) -> tuple[bytes, str] | None:
        """(bytes, format) stored for ``frame`` when it is the frame yielded last."""
        if self._last is not None and self._last[0] == frame.frame_index:
            return self._last[1], self._last[2]
        return None

    def frames(self, rate_hz: float = 0.0, include_unreadable: bool = False
               ) -> Iterator[CameraFrame | UnreadableFrame]:
        if not (rate_hz >= 0.0 and math.isfinite(rate_hz)):
            raise InputError(f"frame rate {rate_hz} Hz must be a finite number >= 0")
        self._counts = counts = _Counts(self.source, 0)
        t_first: float | None = None
        last_bin = None
        for m in ch.read_messages(self.path, [ch.IMAGE, ch.VISION_NO_FIX], allow_truncated=True):
            if m.topic == ch.VISION_NO_FIX:
                rec = m.decode()
                if rec.get("reason") != UNREADABLE:
                    continue
                t_s, index, image_msg = float(rec["t_s"]), int(rec["frame_index"]), None
            else:
                image_msg = m.decode()
                t_s, index = m.t_s, int(m.sequence)
            counts.timed += 1
            if t_first is None:
                t_first = t_s
            if rate_hz > 0.0:
                b = math.floor((t_s - t_first) * rate_hz + _RATE_EPS)
                if b == last_bin:
                    continue
                last_bin = b
            counts.selected += 1
            if image_msg is None:
                counts.bad(index)
                if include_unreadable:
                    yield UnreadableFrame(t_s, index, str(rec.get("detail", "unreadable")))
                continue
            result = self._decode(image_msg, t_s, index)
            if isinstance(result, UnreadableFrame):
                counts.bad(index)
                if include_unreadable:
                    yield result
                continue
            counts.delivered += 1
            self._last = (index, bytes(image_msg.data), str(image_msg.format))
            yield result
        self._last = None

    def _decode(self, msg: Any, t_s: float, index: int) -> CameraFrame | UnreadableFrame:
        buf = np.frombuffer(msg.data, dtype=np.uint8)
        image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
        if image is None:
            return UnreadableFrame(t_s, index, f"recorded {msg.format or 'image'} cannot be decoded")
        if self.expected_size is not None and (image.shape[1], image.shape[0]) != tuple(
                self.expected_size):
            return UnreadableFrame(t_s, index, f"size {image.shape[1]}x{image.shape[0]}, camera "
                                   f"expects {self.expected_size[0]}x{self.expected_size[1]}")
        return CameraFrame(t_s, np.asarray(image, np.uint8), index)
