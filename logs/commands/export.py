"""``fbnav export RUN.mcap --out FILE [--format csv|gpx|kml] [--dead-reckoning]``.

Writes the recording's navigation solution (time, lat/lon, altitude, ``eph_m``, mode) as CSV, GPX
1.1 or KML 2.2 (:mod:`logs.export`; docs/exports.md). The format defaults to the output's suffix.
Times are ISO-8601 UTC when the recording knows the boot-time-to-UTC mapping, otherwise boot
seconds only. A truncated recording is exported with a warning.
"""

from __future__ import annotations

import argparse

from logs import mcap_io


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("export", help="export the navigation solution as CSV, GPX or KML",
                       description="Write the recording's navigation solution (time, lat/lon, "
                                   "altitude, eph_m, mode) as CSV, GPX 1.1 or KML 2.2. Times are "
                                   "ISO-8601 UTC when the recording maps boot time to UTC, else "
                                   "boot seconds only. See docs/exports.md.")
    p.add_argument("mcap", metavar="RUN.mcap", help="an fbnav replay, demo or link recording")
    p.add_argument("--out", required=True, help="output file")
    p.add_argument("--format", help="csv, gpx or kml (default: the --out suffix)")
    p.add_argument("--dead-reckoning", action="store_true",
                   help=f"export {mcap_io.DR_SOLUTION} (the vision-free comparison) instead of "
                        f"{mcap_io.NAV_SOLUTION}")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from logs.export import export

    topic = mcap_io.DR_SOLUTION if args.dead_reckoning else mcap_io.NAV_SOLUTION
    result = export(args.mcap, args.out, args.format, topic)
    print(f"exported {result.count} solutions ({result.duration_s:.1f} s, times: "
          f"{result.time_base}) as {result.format} to {result.out}")
    return 0
