"""Camera frames for the autopilot link: live frame sources and the localiser hand-back.

- :class:`FrameFeeder` — what :class:`logs.link.Link`'s frame worker polls: ``next_frame`` returns a
  :class:`fusion.types.CameraFrame` (capture time ``t_s`` on the **autopilot's boot-time base**)
  when one is due, else ``None`` after a short wait.
- :class:`TimedFrameFeeder` — a video file or frame folder played as a live camera: each frame is
  released when the autopilot clock reaches its capture time (SITL and tests; ``--video FILE`` or
  ``--video FOLDER``). Frames older than :data:`MAX_FRAME_AGE_S` at release are dropped.
- :class:`DeviceFrameFeeder` — an OpenCV camera device; capture time = autopilot time now −
  ``latency_s`` (a guess until the camera's latency is measured).
- :class:`PrecomputedLocalizer` — the navigator's localiser inside the link: the worker thread
  localises a frame outside the navigator lock and hands the result back through it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol

import cv2
import numpy as np

from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, NoFix, NoFixReason, VisionFix
from logs.video import FrameSource, UnreadableFrame

MAX_FRAME_AGE_S = 1.0
"""A frame source's frame older than this at release is dropped (the link started late), s."""


class FrameFeeder(Protocol):
    """Live frames: ``next_frame`` returns one when one is due, else ``None`` after a short wait."""

    def next_frame(self, stop: threading.Event) -> CameraFrame | None: ...


class PrecomputedLocalizer:
    """The navigator's localiser: hands back the result the worker computed for that frame."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._frame: CameraFrame | None = None
        self._result: VisionFix | NoFix | None = None

    def set(self, frame: CameraFrame, result: VisionFix | NoFix) -> None:
        self._frame, self._result = frame, result

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        if frame is self._frame and self._result is not None:
            result, self._frame, self._result = self._result, None, None
            return result
        return NoFix(frame.t_s, NoFixReason.UNREADABLE_FRAME, "frame was not localised")


class TimedFrameFeeder:
    """A video file or frame folder played as a live camera: each frame is released when the
    autopilot clock (``boot_now``, boot seconds) reaches its capture time ``t_s``; ``scale`` is the
    autopilot clock's speed-up over the wall (waits are divided by it)."""

    def __init__(self, source: FrameSource, boot_now: Callable[[], float | None], scale: float,
                 rate_hz: float = 0.0) -> None:
        self._frames = source.frames(rate_hz, include_unreadable=True)
        self._boot_now, self._scale = boot_now, scale
        self._pending: CameraFrame | None = None
        self.ended = False
        self.dropped_late = self.unreadable = 0

    def next_frame(self, stop: threading.Event) -> CameraFrame | None:
        if self._pending is None and not self.ended:
            item = next(self._frames, None)
            if item is None:
                self.ended = True
            elif isinstance(item, UnreadableFrame):
                self.unreadable += 1
                return None
            else:
                self._pending = item
        now = self._boot_now()
        if self._pending is None or now is None:
            stop.wait(0.05)
            return None
        frame = self._pending
        if frame.t_s < now - MAX_FRAME_AGE_S:
            self._pending, self.dropped_late = None, self.dropped_late + 1
            return None
        if frame.t_s > now:
            stop.wait(min((frame.t_s - now) / self._scale, 0.02))
            return None
        self._pending = None
        return frame


class DeviceFrameFeeder:
    """A camera device (OpenCV index); capture time = autopilot time now − ``latency_s``."""

    def __init__(self, index: int, boot_now: Callable[[], float | None],
                 latency_s: float = 0.05) -> None:
        self._cap = cv2.VideoCapture(index)
        if not self._cap.isOpened():
            raise InputError(f"--video {index}: camera device cannot be opened")
        self._boot_now, self.latency_s = boot_now, latency_s
        self._count = 0

    def next_frame(self, stop: threading.Event) -> CameraFrame | None:
        ok, image = self._cap.read()
        now = self._boot_now()
        if not ok or image is None or now is None:
            stop.wait(0.05)
            return None
        self._count += 1
        return CameraFrame(max(now - self.latency_s, 0.0), np.asarray(image, dtype=np.uint8),
                           self._count - 1)

    def close(self) -> None:
        self._cap.release()
