"""``fbnav bench replay``: replay speed as a multiple of real time, the per-stage time budget, and
peak RSS for a one-hour scenario.

Speed. The benchmark scenario (default ``demo_procedural``: a 60 s racetrack over the built-in
procedural map, frames at 5 Hz) is simulated **once** and cached (below), then replayed closed
loop with the full pipeline (real localiser, EKF, dead-reckoning twin, MCAP recording) in a fresh
child process pinned to **one core** (``sched_setaffinity``) with one OpenCV thread and one BLAS
thread. Reported: log seconds per wall second for the whole call (log reading and set-up included)
and for the event loop alone, the same from CPU time (``process_time``, less sensitive to a shared
machine), and the CPU time per stage (:data:`logs.replay.STAGES`, ``process_time``; they add up to
the CPU time of the whole call):

- ``log_reading`` — reading the telemetry log into samples;
- ``setup`` — loading the map, building the localiser, opening the video and the MCAP (the map
  load alone is also reported as ``map_load_cpu_s``; see *Map* below);
- ``video_decode`` — decoding the selected frames (and grabbing the skipped ones);
- ``frame_recording`` — the JPEG encode of each frame, the decode the localiser sees, the write;
- ``navigator`` — EKF (or smoother) and dead-reckoning twin updates, without the localiser;
- ``localiser`` — the vision matcher;
- ``telemetry`` — the remainder: recording every input sample and output record (JSON, protobuf,
  MCAP chunks and compression), solution building, event merging, the progress bar.

Map. A flight loads its map from a file; generating the built-in procedural map takes ~1.5 s of
CPU, which no flight pays. The speed run therefore reads a built-in map from files stored once in
the cache (:func:`cached_map_file`, :mod:`logs.map_file`: each tile a four-corner map, an
uncompressed TIFF and its JSON, ~0.1 s to read; ``map-<key>`` with a key over the map spec, the
generator's and the geodesy's source and the numpy/OpenCV/pymap3d versions). The files are
checked when written to read back **bit-identical** to the generated map (pixels, corners,
homographies, NED origin, name and source string), so the replay — and its recording — is the
same as with the generated map; the report says so (``map_load``, ``map_file``).
``bench_replay(map_from_file=False)`` (``fbnav bench replay --generate-map``) generates it in
the run as before. The memory run still generates the map (as it was measured).

Feature index. Likewise a user prepares a map before flight with ``fbnav map index``; the speed
run's robust matcher loads the map's feature index built once into ``<cache>/feature-index``
(:func:`cached_feature_index`: the levels for 40 m, 100 m and the scenario's height; the index's
own key covers the map's content and the extraction settings) through
``vision.feature_cache_dir``, instead of extracting map features as frames reach them. The index
holds the same features the matcher extracts (``tests/test_map_index.py``), and on
``demo_procedural`` every recorded message was identical with and without it (only the
``config`` metadata names the cache folder); loading it (with its key's hash over the map's
pixels) costs ~0.2 s of setup and saved 0.8-2.4 ms of localiser CPU a frame (two alternated
pairs, load 2; docs/replay.md). ``feature_index=False`` (``--no-feature-index``) runs without one
(``vision.feature_index = off``).
The memory run does not use it (as it was measured).

Memory. Peak RSS is what matters for an hour-long flight, so it is measured on a **one-hour**
version of the same pattern scenario (``duration_s = 3600``, same map, same 5 Hz frames). Its
telemetry is simulated in full (cheap), but its 18 000 frames come from the cheap direct renderer
:class:`logs.bench_frames.DirectRenderer` (one homography warp per map tile straight into the
camera, ~26 ms per frame; the reference renderer's whole-footprint ground crop made it ~95 ms, and
the simulator's independent ray caster would take hours for an hour of frames). The
frames are real 640×480 images at the true poses, so the localiser finds fixes and the whole
pipeline runs as usual; only their appearance is the map's own (memory, not accuracy, is measured
here). The folder is built once and cached, then replayed like the short one in a child process
whose RSS is sampled every second by the parent (``psutil``) next to the child's ``ru_maxrss``. The
samples show whether memory is flat over the hour (RSS at each quarter of the run and the growth
between the second and the last quarter, in MB per hour). ``memory_duration_s`` makes it shorter
(the result then says so); the one-hour target is only called met when the run was an hour long.

Cache: ``$FBNAV_CACHE`` or ``<tempdir>/fbnav-bench-cache``, one folder per scenario named with a
hash of its full specification, written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from fusion.config import FbnavConfig, override
from fusion.errors import InputError
from logs.sim.scenario import ScenarioSpec, benchmark_scenarios, load_scenario

DEFAULT_SCENARIO = "demo_procedural"
ONE_HOUR_S = 3600.0
TARGET_SPEED_X = 10.0
TARGET_RSS_MB = 400.0
RSS_SAMPLE_S = 1.0
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def cache_root(cache_dir: str | Path | None = None) -> Path:
    """The scenario cache folder (created)."""
    root = Path(cache_dir or os.environ.get("FBNAV_CACHE")
                or Path(tempfile.gettempdir()) / "fbnav-bench-cache")
    root.mkdir(parents=True, exist_ok=True)
    return root


def scenario_spec(name: str | Path) -> ScenarioSpec:
    """A benchmark scenario by name (``fbnav scenario list``) or a scenario TOML path."""
    known = benchmark_scenarios()
    if str(name) in known:
        return load_scenario(known[str(name)])
    if Path(name).is_file():
        return load_scenario(name)
    raise InputError(f"bench replay: unknown scenario {name!r}; known: {', '.join(known)}")


def cached_scenario(spec: ScenarioSpec, cache_dir: str | Path | None = None,
                    progress: bool = False) -> Path:
    """The simulated folder of ``spec``, simulated on first use and reused after (module doc)."""
    from logs.sim.simulate import plan_simulation, write_scenario

    text = json.dumps(spec.to_dict(), sort_keys=True, default=str)
    key = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = cache_root(cache_dir) / f"{spec.name}-{key}"
    if (folder / "frames.csv").is_file() and (folder / "telemetry.tlog").is_file():
        return folder
    tmp = folder.with_name(folder.name + f".partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    write_scenario(plan_simulation(spec), tmp, progress=progress)
    (tmp / "spec.json").write_text(text)
    try:
        tmp.rename(folder)
    except OSError:  # another process finished first: use its copy
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def cached_long_scenario(spec: ScenarioSpec, cache_dir: str | Path | None = None,
                         progress: bool = False) -> Path:
    """The memory run's folder: ``spec``'s telemetry simulated in full, frames from the fast
    reference renderer (module doc), cached like :func:`cached_scenario`."""
    import csv

    import cv2
    from tqdm import tqdm

    from fusion.rotations import nav_R_body_from_euler
    from logs.bench_frames import DirectRenderer
    from logs.sim.simulate import plan_simulation, write_scenario

    text = json.dumps({**spec.to_dict(), "camera_frames": "bench_frames.DirectRenderer"},
                      sort_keys=True, default=str)
    key = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = cache_root(cache_dir) / f"{spec.name}-{key}"
    if (folder / "frames.csv").is_file() and (folder / "video.mp4").is_file():
        return folder
    tmp = folder.with_name(folder.name + f".partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    plan = plan_simulation(spec)
    write_scenario(plan, tmp, progress=False, video=False)
    cam = plan.true_camera
    writer = cv2.VideoWriter(str(tmp / "video.mp4"), cv2.VideoWriter.fourcc(*"mp4v"),
                             spec.frame_rate_hz, (cam.width, cam.height))
    if not writer.isOpened():
        raise InputError(f"{tmp}: OpenCV cannot write mp4v video here")
    rows = []
    render = DirectRenderer(plan.geo_map, cam)
    times = np.asarray(plan.frame_t_s, dtype=float)
    s = plan.trajectory.at(times)  # every frame's true state at once
    try:
        for k in tqdm(range(len(times)), desc="rendering frames (fast)", unit="frame",
                      disable=not progress):
            R = nav_R_body_from_euler(float(s.roll_rad[k]), float(s.pitch_rad[k]),
                                      float(s.yaw_rad[k]))
            writer.write(render(R, (float(s.north_m[k]), float(s.east_m[k])),
                                max(float(s.height_agl_m[k]), 1.0)))
            rows.append((k, float(times[k]) + spec.video_clock_offset_s))
    finally:
        writer.release()
    with (tmp / "frames.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame_index", "t_s"])
        w.writerows((k, f"{t:.6f}") for k, t in rows)
    (tmp / "spec.json").write_text(text)
    try:
        tmp.rename(folder)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
    return folder


def long_spec(spec: ScenarioSpec, duration_s: float) -> ScenarioSpec:
    """The same pattern scenario flown for ``duration_s`` (real-flight scenarios cannot be)."""
    if spec.flight is not None:
        raise InputError(f"bench replay: scenario {spec.name} flies a real log of fixed length; "
                         "the memory run needs a pattern scenario (e.g. demo_procedural)")
    return dataclasses.replace(spec, name=f"{spec.name}-{duration_s:g}s", duration_s=duration_s)


def map_files_key(map_spec: str) -> str:
    """Cache key of a built-in map's files: the spec and everything its pixels and corners are
    computed with (the generator's and the geodesy's source, numpy, OpenCV, pymap3d versions)."""
    from importlib.metadata import version

    import cv2

    import fusion.geodesy
    import vision.maps.procedural

    h = hashlib.sha256(map_spec.encode())
    for module in (vision.maps.procedural, fusion.geodesy):
        h.update(Path(str(module.__file__)).read_bytes())
    h.update(f"{np.__version__} {cv2.__version__} {version('pymap3d')}".encode())
    return h.hexdigest()[:16]


def cached_map_file(map_spec: str, cache_dir: str | Path | None = None) -> Path | None:
    """A built-in map (``builtin:...``) stored once as files in the cache
    (:mod:`logs.map_file`: four-corner tiles, bit-identical when read back, checked when
    written); None for a map that already is a file."""
    if not map_spec.startswith("builtin:"):
        return None
    from logs.map_file import TILESET, cached_map_files
    from vision.maps import load_map

    folder = cache_root(cache_dir) / f"map-{map_files_key(map_spec)}"
    if (folder / TILESET).is_file():
        return folder / TILESET
    return cached_map_files(load_map(map_spec), folder)


INDEX_AGL_M = (40.0, 100.0)
"""Heights whose grid levels the bench's feature index holds (``fbnav map index``'s default),
besides the scenario's own."""


def cached_feature_index(spec: ScenarioSpec, folder: Path, config: FbnavConfig,
                         map_file: Path | None, cache_dir: str | Path | None = None
                         ) -> Path | None:
    """The map's feature index (``fbnav map index``) built once into ``<cache>/feature-index``
    for the robust matcher, as a user prepares a map before a flight; the folder to give as
    ``vision.feature_cache_dir`` (None for the paper matcher). The index's key covers the map's
    content and the extraction settings, so a changed map or config gets a new one."""
    if config.vision.matcher != "robust":
        return None
    from logs.map_file import read_map_files
    from vision.camera import load_camera
    from vision.localize.robust import RobustLocalizer
    from vision.maps import load_map
    from vision.maps.index import open_index

    geo_map = read_map_files(map_file) if map_file else load_map(spec.map)
    probe = RobustLocalizer(geo_map, load_camera(folder / "camera.toml"),
                            dataclasses.replace(config.vision, feature_index="off"))
    heights = (*INDEX_AGL_M, *((spec.agl_m,) if spec.flight is None else ()))
    levels = sorted({lv for h in heights for lv in probe.levels_for(h)})
    index_dir = cache_root(cache_dir) / "feature-index"
    open_index(geo_map, probe.extraction_params, index_dir, levels, build=True)
    return index_dir


def _child(folder: str, map_spec: str, map_file: str | None, config: FbnavConfig, out: str,
           conn: Any) -> None:
    """Child process: one core, one OpenCV thread, replay, send the result back."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import cv2

    cv2.setNumThreads(1)
    from logs.map_file import read_map_files
    from logs.replay import ReplayInputs, replay
    from vision.maps import load_map

    try:
        # The map is loaded here, not inside replay(), to time it apart (``map_load_cpu_s``) and
        # to read a built-in map from its cached files (``map_file``, the same map bit for bit)
        # instead of generating it; the load is added back to the setup stage, the wall and CPU
        # times, so the speeds still cover the whole pipeline. ``map_spec`` stays the replay's
        # map spec, so the recording's metadata is the same either way.
        started, cpu_started = time.perf_counter(), time.process_time()
        geo_map = read_map_files(map_file) if map_file else load_map(map_spec)
        map_cpu, map_wall = time.process_time() - cpu_started, time.perf_counter() - started
        result = replay(ReplayInputs.scenario(folder, map_spec), config, out, geo_map=geo_map)
        stage = {**result.stage_s, "setup": result.stage_s["setup"] + map_cpu}
        wall = result.wall_s + map_wall
        result = dataclasses.replace(result, wall_s=wall, cpu_s=result.cpu_s + map_cpu,
                                     stage_s=stage, speed_x_realtime=result.duration_s / wall)
        conn.send(("ok", (result, map_cpu)))
    except Exception as exc:  # noqa: BLE001 - reported by the parent as one line
        import traceback

        where = traceback.extract_tb(exc.__traceback__)[-1]
        conn.send(("error", f"{type(exc).__name__}: {exc} (at {where.filename}:{where.lineno})"))
    finally:
        conn.close()


def replay_isolated(folder: Path, map_spec: str, config: FbnavConfig, out: Path,
                    map_file: Path | None = None
                    ) -> tuple[Any, list[tuple[float, float]], float]:
    """Replay ``folder`` in a fresh child process: (ReplayResult with the map load included,
    [(wall_s, rss_mb)] samples, CPU seconds of the map load). ``map_file``: the map read from
    these files (:func:`cached_map_file`) instead of loaded from ``map_spec``."""
    import psutil

    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    saved = {k: os.environ.get(k) for k in _THREAD_ENV}
    os.environ.update(dict.fromkeys(_THREAD_ENV, "1"))
    try:
        proc = ctx.Process(target=_child, args=(str(folder), map_spec,
                                                str(map_file) if map_file else None, config,
                                                str(out), child_conn))
        proc.start()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    child_conn.close()
    samples: list[tuple[float, float]] = []
    started = time.perf_counter()
    handle = psutil.Process(proc.pid)
    message = None
    while message is None:
        if parent_conn.poll(RSS_SAMPLE_S):
            with contextlib.suppress(EOFError):  # EOF: the child died without an answer
                message = parent_conn.recv()
            break
        with contextlib.suppress(psutil.Error):
            samples.append((time.perf_counter() - started, handle.memory_info().rss / 2**20))
        if not proc.is_alive() and not parent_conn.poll():
            break
    proc.join()
    if message is None:
        raise InputError(f"bench replay: the replay process of {folder} died "
                         f"(exit code {proc.exitcode})")
    if message[0] != "ok":
        raise InputError(f"bench replay: replay of {folder} failed: {message[1]}")
    result, map_cpu = message[1]
    return result, samples, map_cpu


def _speed(result: Any) -> dict[str, Any]:
    stage = dict(result.stage_s)
    loop_wall = result.wall_s - stage.get("log_reading", 0.0) - stage.get("setup", 0.0)
    frames = max(result.frames_used, 1)
    return {
        "duration_s": result.duration_s,
        "frames": result.frames_used,
        "wall_s": result.wall_s,
        "cpu_s": result.cpu_s,
        "speed_x_realtime": result.speed_x_realtime,
        "loop_speed_x_realtime": result.duration_s / loop_wall if loop_wall > 0 else math.inf,
        "cpu_speed_x_realtime": result.duration_s / result.cpu_s if result.cpu_s > 0 else math.inf,
        "stage_s": stage,
        "stage_ms_per_frame": {k: 1000.0 * v / frames for k, v in stage.items()},
        "stage_share": {k: v / result.cpu_s for k, v in stage.items()} if result.cpu_s else {},
        "peak_rss_mb": result.peak_rss_mb,
    }


def _flatness(samples: list[tuple[float, float]], peak_mb: float) -> dict[str, Any]:
    if len(samples) < 4:  # too short a run to judge flatness; the peak is still known
        return {"rss_samples": len(samples), "peak_rss_mb": peak_mb}
    n = len(samples)
    quarters = [samples[min(n - 1, round(q * (n - 1)))][1] for q in (0.25, 0.5, 0.75, 1.0)]
    t_half, rss_half = samples[n // 2]
    t_end, rss_end = samples[-1]
    slope = (rss_end - rss_half) / (t_end - t_half) * 3600.0 if t_end > t_half else 0.0
    return {"rss_samples": n, "rss_mb_at_quarters": quarters,
            "sampled_peak_rss_mb": max(r for _, r in samples),
            "growth_second_half_mb_per_wall_hour": slope, "peak_rss_mb": peak_mb}


def bench_replay(scenario: str | Path = DEFAULT_SCENARIO, *, memory: bool = True,
                 memory_duration_s: float = ONE_HOUR_S, smoother: bool = False,
                 cache_dir: str | Path | None = None, progress: bool = False,
                 map_from_file: bool = True, feature_index: bool = True) -> dict[str, Any]:
    """Speed (and, with ``memory``, the one-hour peak RSS) of a closed-loop replay (module doc).

    ``map_from_file`` (default): the speed run reads a built-in map from its cached files
    (:func:`cached_map_file`) instead of generating it; False generates it in the run.
    ``feature_index`` (default): the speed run's localiser loads the map's feature index
    prepared once in the cache (:func:`cached_feature_index`); False extracts map features as
    it goes."""
    spec = scenario_spec(scenario)
    config = override(FbnavConfig(), "smoother.enabled", True) if smoother else FbnavConfig()
    out_dir = Path(tempfile.mkdtemp(prefix="fbnav-bench-replay-"))
    try:
        folder = cached_scenario(spec, cache_dir, progress)
        map_file = cached_map_file(spec.map, cache_dir) if map_from_file else None
        index_dir = (cached_feature_index(spec, folder, config, map_file, cache_dir)
                     if feature_index else None)
        speed_config = (override(config, "vision.feature_cache_dir", str(index_dir))
                        if index_dir is not None else override(config, "vision.feature_index",
                                                               "off"))
        result, samples, map_cpu = replay_isolated(folder, spec.map, speed_config,
                                                   out_dir / "run.mcap", map_file)
        report: dict[str, Any] = {
            "scenario": spec.name, "map": spec.map, "frame_rate_hz": spec.frame_rate_hz,
            "navigator": "smoother" if smoother else "ekf", "cache": str(folder),
            **_speed(result), "map_load_cpu_s": map_cpu,
            "map_load": ("cached files, bit-identical to the generated map" if map_file
                         else "generated" if spec.map.startswith("builtin:") else "map file"),
            "map_file": str(map_file) if map_file else None,
            "feature_index": str(index_dir) if index_dir is not None else None,
            "target_speed_x_realtime": TARGET_SPEED_X,
            "speed_target_met": result.speed_x_realtime >= TARGET_SPEED_X,
            "cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0],
            "opencv_threads": 1, "cores": 1,
        }
        if memory:
            long = long_spec(spec, memory_duration_s)
            long_folder = cached_long_scenario(long, cache_dir, progress)
            (out_dir / "run.mcap").unlink(missing_ok=True)
            long_result, long_samples, _ = replay_isolated(long_folder, long.map, config,
                                                        out_dir / "long.mcap")
            report["memory"] = {
                "scenario": long.name, "map_load": "generated", "feature_index": None,
                "duration_s": long_result.duration_s,
                "frames": long_result.frames_used, "wall_s": long_result.wall_s,
                "speed_x_realtime": long_result.speed_x_realtime,
                **_flatness(long_samples, long_result.peak_rss_mb),
                "target_rss_mb": TARGET_RSS_MB,
                "one_hour": long_result.duration_s >= ONE_HOUR_S - 1.0,
                "rss_target_met": (long_result.peak_rss_mb <= TARGET_RSS_MB
                                   if long_result.duration_s >= ONE_HOUR_S - 1.0 else None),
            }
        report["speed_rss_samples"] = len(samples)
        return report
    finally:
        shutil.rmtree(out_dir, ignore_errors=True)
