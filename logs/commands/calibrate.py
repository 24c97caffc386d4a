"""``fbnav calibrate``: camera mount and video clock offset from a GPS-healthy log + video segment.

``fbnav calibrate (SCENARIO_DIR | LOG --video FILE --frame-times CSV) --map MAP
[--camera CAMERA.toml] [--from S --to S] [--rate HZ] [--focal] [--out CAMERA_CAL.toml] [--json]``

Prints each estimate ± 1 sigma, the residual RMS before/after, frames used/rejected and the
correlations (or, with ``--json``, all of it as JSON on stdout). ``--out`` writes the corrected
camera TOML; the video offset is recorded in it as the comment ``# video_offset_s = X`` — pass
that value to ``fbnav replay --camera CAMERA_CAL.toml --video-offset X``. ``--from/--to`` are
camera-clock seconds. See docs/calibration.md.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from fusion.errors import InputError
from logs.commands.config_cmd import load_config_file


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("calibrate", help="estimate the camera mount and video clock offset "
                                         "from a segment with good GPS")
    p.add_argument("input", help="scenario folder, or a telemetry log (.tlog)")
    p.add_argument("--map", required=True, help="reference map")
    p.add_argument("--video", help="camera video file (with a log; needs --frame-times)")
    p.add_argument("--frame-times", help="CSV frame_index,t_s (camera clock)")
    p.add_argument("--camera", help="nominal camera TOML (a scenario folder's camera.toml by "
                                    "default)")
    p.add_argument("--from", dest="t_from", type=float, default=-math.inf,
                   help="segment start, camera-clock s")
    p.add_argument("--to", dest="t_to", type=float, default=math.inf,
                   help="segment end, camera-clock s")
    p.add_argument("--rate", type=float, default=0.0, help="use frames at most this often, Hz "
                                                           "(0: every frame)")
    p.add_argument("--focal", action="store_true", help="also estimate a focal-length scale")
    p.add_argument("--no-height-bias", action="store_true",
                   help="do not estimate a constant baro height bias")
    p.add_argument("--detector", choices=("sift", "orb"), default="sift",
                   help="features for frame-to-map matching")
    p.add_argument("--out", help="write the corrected camera TOML here")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--config", help="run configuration TOML (noise levels, GPS health rules)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from logs.calibrate import SegmentFiles, read_segment
    from vision.calibration.correspondences import MatchSettings
    from vision.calibration.estimate import CalibrationConfig, calibrate
    from vision.calibration.output import calibrated_camera_toml, summary
    from vision.camera import load_camera
    from vision.maps import load_map

    config = load_config_file(args.config)
    src = Path(args.input)
    if src.is_dir():
        if args.video or args.frame_times:
            raise InputError(f"{src}: a scenario folder brings its own video; drop --video")
        files = SegmentFiles.scenario(src)
    elif src.is_file():
        if not args.video or not args.frame_times:
            raise InputError(f"{src}: a log needs --video FILE and --frame-times CSV")
        files = SegmentFiles(src, Path(args.video), Path(args.frame_times), None)
    else:
        raise InputError(f"{src}: no such scenario folder or log")
    if args.rate < 0 or not math.isfinite(args.rate):
        raise InputError(f"--rate {args.rate} must be >= 0")
    camera = load_camera(args.camera) if args.camera else None
    geo_map = load_map(args.map)
    settings = MatchSettings(detector=args.detector,
                             max_slant_range_m=config.vision.max_slant_range_m,
                             min_depression_deg=config.vision.min_depression_deg)
    segment = read_segment(files, geo_map, camera, config=config, t_from_s=args.t_from,
                           t_to_s=args.t_to, rate_hz=args.rate, settings=settings,
                           progress=not (args.quiet or args.json))
    cal_cfg = CalibrationConfig.from_config(config, estimate_focal=args.focal,
                                            estimate_height_bias=not args.no_height_bias)
    result = calibrate(segment.frames, segment.track, segment.camera, cal_cfg)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(calibrated_camera_toml(result, str(src)), encoding="utf-8")
    if args.json:
        record = {**result.as_dict(), "input": str(src), "out": args.out,
                  "frames_read": segment.frames_read, "frames_unmatched": segment.frames_unmatched,
                  "frames_unreadable": segment.frames_unreadable,
                  "extraction_cpu_s": segment.cpu_s}
        print(json.dumps(record, indent=2, sort_keys=True))
    else:
        print(f"segment: {segment.frames_read} frames with healthy GPS, "
              f"{segment.frames_unmatched} without enough map matches, "
              f"{segment.frames_unreadable} unreadable")
        print(summary(result))
        if args.out:
            print(f"written {args.out} (video offset in its '# video_offset_s' comment)")
    return 0
