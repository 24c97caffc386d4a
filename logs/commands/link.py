"""``fbnav link``: feed the autopilot over MAVLink while the estimate deserves trust (logs/link.py).

``fbnav link --autopilot URL --map MAP --camera CAMERA.toml --video SOURCE
[--profile ardupilot-gps|ardupilot-extnav|px4] [--gate-m EPH] [--rate HZ] [--record RUN.mcap]
[--time-scale X] [--calibrate-online [--calibration-rate HZ]] [--config FILE]``. ``URL`` is
``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
``tcp:HOST:PORT`` or ``serial:DEVICE[:BAUD]``; ``SOURCE`` a camera device index, a video file
(with ``--frame-times``) or a frame folder (with ``frames.csv``). Runs until Ctrl-C (or
``--duration``), printing every announcement; see docs/autopilot.md for the autopilot side.
``--calibrate-online`` calibrates the camera mount and clock offset while GPS is healthy and
switches to the calibrated camera once it is ready (logs/link_calibration.py, docs/calibration.md).
Frames without a fix are paired by the visual odometry (``vision.odometry``, as in ``fbnav replay``).
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from fusion.config import override
from fusion.errors import InputError
from fusion.link_logic import LinkEvent
from logs import mavlink_link as ml
from logs.commands.config_cmd import load_config_file
from logs.link import Link
from logs.link_frames import DeviceFrameFeeder, FrameFeeder, TimedFrameFeeder

__all__ = ["DeviceFrameFeeder", "TimedFrameFeeder", "add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("link", help="feed the autopilot over MAVLink while the estimate is trusted")
    p.add_argument("--autopilot", required=True, help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
                                                      "or serial:DEVICE[:BAUD]")
    p.add_argument("--map", required=True, help="reference map (tiles CSV, image+JSON, GeoTIFF, builtin:...)")
    p.add_argument("--camera", required=True, help="camera TOML")
    p.add_argument("--video", required=True, help="camera device index, video file or frame folder")
    p.add_argument("--frame-times", help="CSV frame_index,t_s for a video file or folder")
    p.add_argument("--video-offset", type=float, default=0.0,
                   help="camera clock minus autopilot clock for --frame-times, s")
    p.add_argument("--camera-latency", type=float, default=0.05,
                   help="capture-to-read delay of a camera device, s (capture time = now - this)")
    p.add_argument("--profile", choices=("ardupilot-gps", "ardupilot-extnav", "px4"), help="link.profile")
    p.add_argument("--gate-m", type=float, help="link.gate_m: send only while eph <= this, m")
    p.add_argument("--rate", type=float, help="link.rate_hz")
    p.add_argument("--record", help="record inputs, solutions and outputs to this MCAP file")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="the autopilot runs X times faster than real time (SITL speed-up)")
    p.add_argument("--sysid", type=int, help="autopilot system id (default: first vehicle heartbeat)")
    p.add_argument("--compid", type=int, help="autopilot component id")
    p.add_argument("--signing-key-file", help="file with a 32-byte MAVLink2 signing key (64 hex digits)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (autopilot time scale)")
    p.add_argument("--calibrate-online", action="store_true",
                   help="calibrate mount and clock offset while GPS is healthy; use it once ready")
    p.add_argument("--calibration-rate", type=float, default=1.0,
                   help="most camera frames per second given to the online calibration (1 Hz)")
    p.add_argument("--config", help="run configuration TOML")
    p.set_defaults(func=run)


def _signing_key(path: str | None) -> bytes | None:
    if path is None:
        return None
    try:
        text = Path(path).read_text(encoding="ascii").strip()
        key = bytes.fromhex(text)
    except (OSError, ValueError, UnicodeError):
        raise InputError(f"{path}: signing key must be 64 hex digits") from None
    if len(key) != 32:
        raise InputError(f"{path}: signing key must be 32 bytes (64 hex digits), got {len(key)}")
    return key


def _frames(args: argparse.Namespace, boot_now: Callable[[], float | None], scale: float,
            expected: tuple[int, int], rate_hz: float) -> FrameFeeder:
    from logs.video import open_frame_source

    if args.video.isdigit():
        return DeviceFrameFeeder(int(args.video), boot_now, args.camera_latency)
    source = open_frame_source(args.video, args.frame_times, args.video_offset, expected)
    return TimedFrameFeeder(source, boot_now, scale, rate_hz)


def _print_event(event: LinkEvent) -> None:
    print(f"[{event.t_s:9.2f} s] {event.text}", flush=True)


def run(args: argparse.Namespace) -> int:
    from logs.replay import make_localizer
    from vision.camera import load_camera
    from vision.maps import load_map

    config = load_config_file(args.config)
    for flag, key in (("profile", "link.profile"), ("gate_m", "link.gate_m"), ("rate", "link.rate_hz")):
        value = getattr(args, flag)
        if value is not None:
            config = override(config, key, value)
    geo_map = load_map(args.map)
    camera = load_camera(args.camera)
    localizer = make_localizer(config, geo_map, camera)
    clock = ml.ScaledClock(args.time_scale)
    connection = ml.MavlinkConnection(args.autopilot, signing_key=_signing_key(args.signing_key_file))
    recorder = None
    if args.record:
        from logs.mcap_io import fbnav_recorder

        recorder = fbnav_recorder(args.record)
    calibration = None
    if args.calibrate_online:
        from logs.link_calibration import online_calibration

        calibration = online_calibration(config, geo_map, camera, rate_hz=args.calibration_rate,
                                         applied_offset_s=0.0 if args.video.isdigit() else args.video_offset)
    link = Link(config, connection, geo_map.ltp, geo_map.ground_elevation_amsl_m, localizer=localizer,
                clock=clock, sysid=args.sysid, compid=args.compid, recorder=recorder,
                calibration=calibration, on_event=_print_event, camera=camera)
    link.frames = _frames(args, link.boot_now, clock.scale,
                          (camera.width, camera.height), config.replay.frame_rate_hz)
    print(f"fbnav link: {config.link.profile} on {args.autopilot}, gate {config.link.gate_m:g} m, "
          f"{link.rate_hz:g} Hz; Ctrl-C stops", flush=True)
    stop = threading.Event()
    try:
        link.run(args.duration, stop)
    except KeyboardInterrupt:
        stop.set()
        link.close()
    finally:
        connection.close()
        close = getattr(link.frames, "close", None)
        if close is not None:
            close()
    counts, stats = link.report()
    print(f"fbnav link: {stats.received} messages ({stats.malformed} malformed, {stats.other_sources} "
          f"from other sources, {stats.commands_ignored} commands ignored), {counts.frames} frames, "
          f"{counts.fixes} fixes, {counts.odometry_fused} odometry displacements, {counts.outputs} "
          f"position outputs, {counts.statustexts} announcements",
          file=sys.stderr)
    return 0
