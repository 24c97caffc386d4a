"""``fbnav demo``: the README's main job on the built-in procedural map (nothing from outside the repo).

1. simulates the ``demo_procedural`` benchmark scenario (or the given ``--map`` / ``--flight``):
   telemetry, camera video, ground truth;
2. replays it closed loop — vision fixes from the robust localiser fused with airspeed-heading dead
   reckoning in the EKF, GPS denied part-way — recording everything to ``run.mcap``; the replay
   reads only what a real flight has (never truth.csv or scenario.json);
3. evaluates the recording against the simulator's truth: ``evaluation.json`` and ``evaluation.png``;
4. saves a picture of one camera frame beside the reference view the map predicts.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from logs.commands.config_cmd import load_config_file
from logs.commands.simulate import add_scenario_arguments, spec_from_args
from logs.evaluate import evaluate, plot
from logs.replay import ReplayInputs, replay
from logs.sim.scenario import benchmark_scenarios, load_scenario
from logs.sim.simulate import (
    SimulationPlan,
    camera_source,
    plan_simulation,
    render_frames,
    write_scenario,
)
from vision.render import render_reference_view
from vision.simcam import CameraSource


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("demo", help="simulate and run the pipeline on the built-in map (main job)")
    add_scenario_arguments(p)
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--config", help="run configuration TOML (fbnav config show)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def headline(figures: dict[str, Any]) -> str:
    """The demo's headline numbers as a few lines of text."""
    def stat(d: Any) -> str:
        if not isinstance(d, dict) or d.get("mean") is None:
            return "n/a"
        return f"mean {d['mean']:.2f} m, p95 {d['p95']:.2f} m, max {d['max']:.2f} m"

    lines = ["  headline (simulated):"]
    lines.append(f"    navigation error, whole run: {stat(figures.get('horizontal_error_m'))}")
    after = figures.get("after_gps_lost")
    if isinstance(after, dict):
        lines.append(f"    navigation error after GPS loss: {stat(after.get('horizontal_error_m'))}")
    dr = figures.get("dead_reckoning_after_gps_lost_error_m")
    if dr is not None:
        lines.append(f"    pure dead reckoning after GPS loss (no vision): {stat(dr)}")
    for key, label in (("nees_95_coverage", "truth inside the 95 % ellipse"),
                       ("coverage_50", "truth inside the 50 % ellipse"),
                       ("vision_fix_rate", "vision fix rate")):
        value = figures.get(key)
        if isinstance(value, int | float):
            lines.append(f"    {label}: {100 * value:.1f} %")
    err, eph, nees = (figures.get("horizontal_error_m") or {}).get("median"), \
        figures.get("median_eph_m"), figures.get("nees_mean")
    if isinstance(err, float) and isinstance(eph, float) and isinstance(nees, float):
        lines.append(f"    consistency: median eph {eph:.2f} m against a median error of {err:.2f} m; "
                     f"mean NEES {nees:.2f} (2 if the covariance is honest)")
    return "\n".join(lines)


def comparison_picture(
    plan: SimulationPlan, frame_index: int, path: Path, source: CameraSource | None = None
) -> Path:
    """Save the simulated camera frame beside the reference view rendered at the true pose."""
    _, t, image, _ = next(render_frames(plan, source, range(frame_index, frame_index + 1)))
    s = plan.trajectory.at(np.array([t]))
    ref = render_reference_view(plan.geo_map, plan.camera, s.nav_R_body(0),
                                (float(s.north_m[0]), float(s.east_m[0])), float(s.height_agl_m[0]))
    ref_img = ref.image.copy()
    ref_img[~ref.valid] = (ref_img[~ref.valid] // 3) + 60
    canvas = np.hstack([image, np.full((image.shape[0], 8, 3), 255, np.uint8), ref_img])
    for text, x in (("simulated camera (appearance: " + plan.spec.appearance + ")", 10),
                    ("reference view from the map", image.shape[1] + 18)):
        cv2.putText(canvas, text, (x, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(canvas, text, (x, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), canvas)
    return path


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    base = load_scenario(benchmark_scenarios()["demo_procedural"])
    spec = spec_from_args(args, base=base)
    print(f"fbnav demo: simulating scenario {spec.name!r} over {spec.map} "
          f"({'flight ' + spec.flight if spec.flight else spec.pattern}, appearance {spec.appearance}, "
          f"seed {spec.seed})")
    plan = plan_simulation(spec)
    source = camera_source(plan)
    out = write_scenario(plan, args.out, progress=not args.quiet, source=source)
    picture = comparison_picture(plan, plan.frame_t_s.size // 3, out / "frame_vs_reference.png",
                                 source)
    del source  # the camera texture is large; free it before the replay
    config = load_config_file(args.config)
    print("fbnav demo: replaying closed loop (vision + EKF), GPS denied from "
          f"{spec.gps_denied_from_s:g} s")
    run_mcap = out / "run.mcap"
    replay(ReplayInputs.scenario(out, spec.map, spec.video_clock_offset_s), config, run_mcap,
           geo_map=plan.geo_map, progress=not args.quiet)
    figures = evaluate(run_mcap, out / "truth.csv")
    (out / "evaluation.json").write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    png = plot(run_mcap, out / "truth.csv", out / "evaluation.png", geo_map=plan.geo_map)
    print(f"  {plan.frame_t_s.size} frames, {plan.trajectory.duration_s:.0f} s, path "
          f"{plan.trajectory.path_length_m():.0f} m, GPS denied from "
          f"{'never' if math.isinf(spec.gps_denied_from_s) else f'{spec.gps_denied_from_s:.0f} s'}")
    print(f"  frames with >= 80 % of the footprint on valid imagery: {100 * plan.usable_fraction:.1f} %")
    print(f"  scenario folder: {out} (telemetry.tlog, video.mp4, frames.csv, camera.toml, truth.csv, "
          "scenario.json)")
    print(f"  picture: {picture}")
    print(f"  recording: {run_mcap} (open it in Foxglove); evaluation: {out / 'evaluation.json'}, {png}")
    print(headline(figures))
    print(f"  done in {time.perf_counter() - started:.1f} s")
    return 0
