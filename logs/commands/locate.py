"""``fbnav locate``: one camera image against the map -> a fix with its covariance, or a reasoned no-fix.

Exit codes: 0 with a fix, 3 with "no fix", 2 for bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

from fusion.config import override
from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.types import CameraFrame, VisionFix
from logs.commands.config_cmd import load_config_file

EXIT_NO_FIX = 3


def _floats(text: str, flag: str, counts: tuple[int, ...]) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"{flag} expects comma-separated numbers (got {text!r})") from None
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise InputError(f"{flag} expects {' or '.join(map(str, counts))} finite numbers (got {text!r})")
    return values


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("locate", help="locate one camera image on the map")
    p.add_argument("--map", required=True, help="reference map")
    p.add_argument("--image", required=True, help="camera image (any format OpenCV reads)")
    p.add_argument("--camera", required=True, help="camera TOML")
    p.add_argument("--attitude", required=True, help="ROLL,PITCH,YAW in degrees (aerospace ZYX)")
    p.add_argument("--agl", required=True, type=float, help="camera height above ground, m")
    p.add_argument("--prior", required=True,
                   help="LAT,LON[,SIGMA_M]: where to search (sigma default 20 m)")
    p.add_argument("--matcher", choices=("robust", "paper"), default=None, help="vision.matcher")
    p.add_argument("--dem", metavar="SPEC", help="vision.dem: terrain under the map (GeoTIFF DEM "
                   "or builtin:slope?...; --agl is then above the map's reference elevation)")
    p.add_argument("--relocalise", action="store_true", help="search much wider (prior is lost)")
    p.add_argument("--config", help="run configuration TOML")
    p.add_argument("--json", action="store_true", help="print JSON (default: a short text line)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from logs.replay import make_localizer  # heavy imports only when locating
    from vision.camera import load_camera
    from vision.localize.robust import result_as_dict
    from vision.maps import load_map

    config = load_config_file(args.config)
    if args.matcher:
        config = override(config, "vision.matcher", args.matcher)
    if args.dem:
        config = override(config, "vision.dem", args.dem)
    roll, pitch, yaw = _floats(args.attitude, "--attitude", (3,))
    prior = _floats(args.prior, "--prior", (2, 3))
    sigma = prior[2] if len(prior) == 3 else 20.0
    if not (math.isfinite(args.agl) and args.agl > 0):
        raise InputError(f"--agl {args.agl} must be a positive height in metres")
    if sigma <= 0:
        raise InputError(f"--prior sigma {sigma} must be positive")
    image_path = Path(args.image)
    if not image_path.is_file():
        raise InputError(f"{image_path}: image not found")
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    camera = load_camera(args.camera)
    geo_map = load_map(args.map)
    north, east = (float(v) for v in geo_map.ne_from_latlon(prior[0], prior[1]))
    localizer = make_localizer(config, geo_map, camera)
    s = config.sensors
    loc_prior = LocalizerPrior(
        t_s=0.0, north_m=north, east_m=east, covariance_ne=np.eye(2) * sigma**2,
        roll_rad=math.radians(roll), pitch_rad=math.radians(pitch), yaw_rad=math.radians(yaw),
        height_agl_m=float(args.agl), sigma_roll_rad=math.radians(s.attitude_sigma_deg),
        sigma_pitch_rad=math.radians(s.attitude_sigma_deg),
        sigma_yaw_rad=math.radians(s.yaw_sigma_deg), sigma_height_m=s.height_sigma_m,
        relocalise=args.relocalise,
    )
    if image is None:
        # an unreadable file is the localiser's "unreadable frame", not a crash
        from fusion.types import NoFix, NoFixReason

        result: VisionFix | NoFix = NoFix(0.0, NoFixReason.UNREADABLE_FRAME,
                                          f"{image_path}: OpenCV cannot decode it")
    else:
        result = localizer.locate(CameraFrame(0.0, image), loc_prior)
    out = result_as_dict(result, geo_map)
    if args.json:
        print(json.dumps(out, indent=2))
    elif isinstance(result, VisionFix):
        print(f"fix: {out['lat_deg']:.7f}, {out['lon_deg']:.7f} (north {result.north_m:.2f} m, "
              f"east {result.east_m:.2f} m), eph {result.eph_m:.2f} m, {out['inliers']} inliers, "
              f"{out['time_ms']:.0f} ms")
    else:
        print(f"no fix: {out['reason']} ({out['detail']})")
    return 0 if isinstance(result, VisionFix) else EXIT_NO_FIX
