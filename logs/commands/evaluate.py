"""``fbnav evaluate RUN.mcap [--truth TRUTH.csv|gps] [--json OUT.json] [--plot OUT.png] [--map MAP]``.

Truth is a scenario's truth.csv or, with ``--truth gps`` (the default), the log's own GPS as the
run recorded it. Prints the headline figures; the full set goes to ``--json`` (or stdout).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from fusion.errors import InputError
from logs import mcap_io
from logs.evaluate import evaluate, plot


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="error, consistency and vision figures of a replay")
    p.add_argument("mcap", help="replay recording (RUN.mcap)")
    p.add_argument("--truth", default="gps", help="truth.csv, or 'gps' for the log's own GPS")
    p.add_argument("--json", help="write the figures as JSON here")
    p.add_argument("--plot", help="write the picture (PNG) here")
    p.add_argument("--map", help="map drawn under the track (default: the run's map if loadable)")
    p.add_argument("--max-gap", type=float, help="largest truth gap to interpolate across, s")
    p.set_defaults(func=run)


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float) and math.isfinite(value):
        return f"{value:.2f}{unit}"
    return str(value)


def headline(figures: dict[str, Any]) -> list[str]:
    """A few lines of the most important figures."""
    err = figures.get("horizontal_error_m") or {}
    lines = [f"horizontal error: mean {_fmt(err.get('mean'), ' m')}, p95 {_fmt(err.get('p95'), ' m')}"
             f", max {_fmt(err.get('max'), ' m')}; slope {_fmt(figures.get('error_slope_mps'), ' m/s')}",
             f"consistency: 95 % ellipse coverage {_fmt(figures.get('nees_95_coverage'))}, median eph "
             f"{_fmt(figures.get('median_eph_m'), ' m')}",
             f"vision: fix rate {_fmt(figures.get('vision_fix_rate'))}, rejected "
             f"{_fmt(figures.get('vision_rejected_rate'))}, fix error mean "
             f"{_fmt((figures.get('vision_fix_error_m') or {}).get('mean'), ' m')}"]
    after = figures.get("after_gps_lost")
    if after and after.get("horizontal_error_m"):
        e = after["horizontal_error_m"]
        lines.append(f"without GPS (from {_fmt(figures.get('gps_lost_from_s'), ' s')}): mean "
                     f"{_fmt(e['mean'], ' m')}, max {_fmt(e['max'], ' m')}")
    dr = figures.get("dead_reckoning_after_gps_lost_error_m")
    if dr:
        lines.append(f"pure dead reckoning without GPS: mean {_fmt(dr['mean'], ' m')}, max "
                     f"{_fmt(dr['max'], ' m')}")
    est = figures.get("estimation_after_gps_lost") or {}
    wind, bias = est.get("wind_error_mps"), est.get("heading_bias_error_deg")
    if wind or bias:
        lines.append("estimation without GPS: wind error mean/max "
                     f"{_fmt((wind or {}).get('mean'))}/{_fmt((wind or {}).get('max'), ' m/s')}, "
                     f"heading-bias error mean/max {_fmt((bias or {}).get('mean'))}/"
                     f"{_fmt((bias or {}).get('max'), ' deg')}")
    return lines


def _map_for_plot(args: argparse.Namespace) -> Any:
    from vision.maps import load_map

    spec = args.map or mcap_io.read_metadata(args.mcap).get("inputs", {}).get("map", "")
    if not spec:
        return None
    try:
        return load_map(spec)
    except InputError as exc:
        if args.map:
            raise
        print(f"note: run's map not loadable ({exc}); picture drawn without it")
        return None


def run(args: argparse.Namespace) -> int:
    figures = evaluate(args.mcap, args.truth, max_gap_s=args.max_gap)
    for line in headline(figures):
        print(line)
    text = json.dumps(figures, indent=2, sort_keys=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n", encoding="utf-8")
        print(f"figures: {args.json}")
    else:
        print(text)
    if args.plot:
        out = plot(args.mcap, args.truth, args.plot, geo_map=_map_for_plot(args),
                   max_gap_s=args.max_gap)
        print(f"picture: {out}")
    return 0
