"""``fbnav replay``: a log (+ video) or a scenario folder through the navigator into an MCAP.

``fbnav replay (SCENARIO_DIR | LOG [--video FILE | --images DIR] [--frame-times CSV]
[--camera TOML]) --map MAP --out RUN.mcap [--mode closed-loop|open-loop] [--matcher robust|paper]
[--dem SPEC] [--smoother] [--gps-denied-from S] [--video-offset S] [--config FILE]`` (see logs/replay.py).
A scenario folder is read as a real flight would be: telemetry.tlog, video.mp4, frames.csv,
camera.toml — never truth.csv or scenario.json.

``fbnav replay RUN.mcap --out NEW.mcap [--config FILE] [--map MAP]`` replays an MCAP recorded
earlier by fbnav from its input channels (logs/mcap_input.py); without ``--config`` the recording's
own config is used (flags still override it), without ``--map`` its recorded map spec.
A DataFlash log (.bin) is accepted wherever a tlog is (logs/flight_log.py).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fusion.config import override
from fusion.errors import InputError
from logs.commands.config_cmd import load_config_file
from logs.mcap_input import is_mcap, read_recorded_setup
from logs.replay import ReplayInputs, replay


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay a log (+ video) or a scenario into an MCAP recording")
    p.add_argument("input", help="scenario folder, a telemetry log (.tlog), a DataFlash log "
                   "(.bin) or an MCAP recorded by fbnav replay")
    p.add_argument("--map", help="reference map (tiles CSV, image+JSON, GeoTIFF, builtin:procedural)")
    p.add_argument("--out", required=True, help="output MCAP file")
    frames = p.add_mutually_exclusive_group()
    frames.add_argument("--video", help="camera video file (needs --frame-times)")
    frames.add_argument("--images", help="folder of camera images (frames.csv inside or --frame-times)")
    p.add_argument("--frame-times", help="CSV frame_index,t_s (capture times on the camera clock)")
    p.add_argument("--camera", help="camera TOML (a scenario folder's camera.toml by default)")
    p.add_argument("--video-offset", type=float, default=0.0,
                   help="camera clock minus autopilot clock, s (t_autopilot = t_camera - S)")
    p.add_argument("--mode", choices=("closed-loop", "open-loop"), help="replay.mode")
    p.add_argument("--matcher", choices=("robust", "paper"), help="vision.matcher")
    p.add_argument("--dem", metavar="SPEC", help="vision.dem: terrain under the map (GeoTIFF DEM "
                   "or builtin:slope?.../builtin:hill?...; docs/terrain.md)")
    p.add_argument("--smoother", action="store_true", default=None,
                   help="smoother.enabled: the GTSAM fixed-lag smoother instead of the EKF")
    p.add_argument("--gps-denied-from", type=float, help="ignore GPS from this boot time, s")
    p.add_argument("--latency", type=float, help="replay.processing_latency_s")
    p.add_argument("--frame-rate", type=float, help="replay.frame_rate_hz (0: every frame)")
    p.add_argument("--config", help="run configuration TOML")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


_OVERRIDES = (("mode", "replay.mode"), ("matcher", "vision.matcher"), ("dem", "vision.dem"),
              ("smoother", "smoother.enabled"), ("gps_denied_from", "replay.gps_denied_from_s"),
              ("latency", "replay.processing_latency_s"), ("frame_rate", "replay.frame_rate_hz"))


def inputs_from_args(args: argparse.Namespace) -> ReplayInputs:
    """The files a replay reads, from the command line (scenario folder or log + frames)."""
    src = Path(args.input)
    changes: dict[str, Any] = {}
    if src.is_dir():
        inputs = ReplayInputs.scenario(src, args.map, args.video_offset)
    elif src.is_file() and is_mcap(src):
        if args.video or args.images or args.frame_times:
            raise InputError(f"{src}: an MCAP recording brings its own frames (no --video, "
                             "--images or --frame-times)")
        return ReplayInputs.recording(src, args.map, args.camera)
    elif src.is_file():
        inputs = ReplayInputs(src, args.map, video_offset_s=args.video_offset)
    else:
        raise InputError(f"{src}: no such scenario folder or log")
    frames = args.video or args.images
    if frames:
        changes["frames"] = Path(frames)
        changes["frame_times"] = Path(args.frame_times) if args.frame_times else None
    elif args.frame_times:
        changes["frame_times"] = Path(args.frame_times)
    if args.camera:
        changes["camera"] = Path(args.camera)
    if args.video and changes.get("frame_times") is None:
        raise InputError(f"{args.video}: --video needs --frame-times CSV (frame_index,t_s)")
    return ReplayInputs(**{**{f: getattr(inputs, f) for f in ReplayInputs.__dataclass_fields__},
                           **changes})


def run(args: argparse.Namespace) -> int:
    inputs = inputs_from_args(args)
    config = load_config_file(args.config)
    if args.config is None and inputs.is_recording:
        config = read_recorded_setup(inputs.telemetry).config or config
    for flag, key in _OVERRIDES:
        value = getattr(args, flag, None)
        if value is not None:
            config = override(config, key, value)
    result = replay(inputs, config, args.out, progress=not args.quiet)
    print(result.summary())
    return 0
