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
    r = bsub.add_parser("replay", help="replay speed (x real time, one core), stage budget, "
                        "peak RSS of a one-hour scenario")
    r.add_argument("--scenario", default="demo_procedural",
                   help="benchmark scenario name or TOML (default demo_procedural, 5 Hz)")
    r.add_argument("--memory-duration", type=float, default=3600.0,
                   help="length of the memory run, s (default 3600: one hour)")
    r.add_argument("--no-memory", action="store_true", help="speed only (no long memory run)")
    r.add_argument("--smoother", action="store_true", help="the GTSAM smoother instead of the EKF")
    r.add_argument("--cache", help="scenario cache folder (default $FBNAV_CACHE or "
                   "<tempdir>/fbnav-bench-cache)")
    r.add_argument("--generate-map", action="store_true",
                   help="speed run: generate the procedural map in the run instead of loading "
                   "the copy stored in the cache as four-corner map files (as before session 5)")
    r.add_argument("--no-feature-index", action="store_true",
                   help="speed run: extract the map's features in the run instead of loading "
                   "the feature index prepared once in the cache")
    r.add_argument("--json", action="store_true", help="print JSON")
    r.set_defaults(func=run_replay)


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


def run_replay(args: argparse.Namespace) -> int:
    from logs.bench_replay import bench_replay

    result = bench_replay(args.scenario, memory=not args.no_memory,
                          memory_duration_s=args.memory_duration, smoother=args.smoother,
                          cache_dir=args.cache, progress=not args.json,
                          map_from_file=not args.generate_map,
                          feature_index=not args.no_feature_index)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{result['scenario']}: {result['duration_s']:.0f} s of log, {result['frames']} frames "
          f"in {result['wall_s']:.1f} s: {result['speed_x_realtime']:.1f}x real time "
          f"(loop {result['loop_speed_x_realtime']:.1f}x, CPU {result['cpu_speed_x_realtime']:.1f}x;"
          f" target {result['target_speed_x_realtime']:g}x), peak RSS {result['peak_rss_mb']:.0f} MB")
    for stage, ms in result["stage_ms_per_frame"].items():
        print(f"  {stage:16s} {ms:8.2f} ms/frame  {100 * result['stage_share'][stage]:5.1f} %")
    mem = result.get("memory")
    if mem:
        print(f"memory run {mem['scenario']}: {mem['duration_s']:.0f} s, peak RSS "
              f"{mem['peak_rss_mb']:.0f} MB (target {mem['target_rss_mb']:g} MB"
              f"{'' if mem['one_hour'] else ', NOT a one-hour run'}), RSS at quarters "
              f"{[round(v) for v in mem.get('rss_mb_at_quarters', [])]} MB")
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
