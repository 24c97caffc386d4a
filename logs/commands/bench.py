"""``fbnav bench filter|...``: speed benchmarks (targets are measured here, never in unit tests)."""

from __future__ import annotations

import argparse
import json
import os


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("bench", help="speed benchmarks")
    bsub = p.add_subparsers(dest="bench_command", metavar="WHAT", required=True)
    f = bsub.add_parser("filter", help="one EKF predict + gated 2-D update: production vs filterpy")
    f.add_argument("-n", type=int, default=20000, help="iterations (default 20000)")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--json", action="store_true", help="print JSON")
    f.set_defaults(func=run_filter)
    v = bsub.add_parser("vision", help="time each matcher on the same simulated 640x480 frames")
    v.add_argument("-n", type=int, default=40, help="frames (default 40)")
    v.add_argument("--matcher", action="append", choices=("robust", "paper"),
                   help="matcher(s) to time (default both)")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--json", action="store_true", help="print JSON")
    v.set_defaults(func=run_vision)


def run_filter(args: argparse.Namespace) -> int:
    from fusion.bench import bench_filter

    result = bench_filter(n=args.n, seed=args.seed)
    result["cpu_count"] = os.cpu_count()
    result["load_average_1min"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0


def run_vision(args: argparse.Namespace) -> int:
    from vision.localize.bench import bench_vision

    result = bench_vision(n_frames=args.n, matchers=tuple(args.matcher or ("robust", "paper")),
                          seed=args.seed)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0
