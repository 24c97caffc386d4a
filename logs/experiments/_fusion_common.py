"""Shared machinery of the fusion experiments (closed loop, fix rate, map gap): simulate a benchmark
scenario once into a cache folder, replay it closed loop, evaluate it against its truth, and turn the
evaluation into one flat, frozen record.

Cache layout under a work directory ``W`` (nothing here is ever deleted):

- ``W/<scenario>_s<seed>/``          the simulated scenario folder (``fbnav simulate`` output);
- ``W/runs/<scenario>_s<seed>_<variant>.mcap`` and ``.eval.json``  one replay and its evaluation.

A run is simulated / replayed only when its file is missing, or always with ``fresh=True`` (the
replay and evaluation; a simulated folder is a pure function of the scenario and seed and is
always reused). The pure dead-reckoning figures come from the same replay: in closed loop
:func:`logs.replay.replay` runs a second navigator without a localiser (same GPS denial) and
records it on ``/dead_reckoning/solution`` — that is exactly a vision-disabled replay.

CPU time is ``time.process_time()`` of the replay call (this process, all threads).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fusion.config import FbnavConfig
from fusion.errors import InputError
from fusion.localizer import Localizer, LocalizerPrior
from fusion.types import CameraFrame, NoFix, VisionFix
from logs.evaluate import evaluate
from logs.sim.scenario import ScenarioSpec, benchmark_scenarios, load_scenario

LEVELS = ("same", "mild", "perturbed", "hard")
"""Appearance levels, in order of difficulty (the benchmark scenario names end in them)."""
BASES = ("alfa_turku", "lawnmower_turku")
"""Scenario families that exist at every appearance level (``<base>_<level>.toml``)."""
TUNING_SEEDS = {"alfa_turku": 101, "lawnmower_turku": 202}
"""The committed scenarios' own seeds: the filter was developed on these (rows marked "tuning")."""


def scenario_name(base: str, level: str) -> str:
    """``alfa_turku`` + ``hard`` → ``alfa_turku_hard`` (InputError for an unknown level)."""
    if level not in LEVELS:
        raise InputError(f"appearance level {level!r} is not one of {', '.join(LEVELS)}")
    return f"{base}_{level}"


def scenario_spec(name: str, seed: int) -> ScenarioSpec:
    """The benchmark scenario ``name`` (bench/scenarios or a TOML path) with its seed replaced."""
    scenarios = benchmark_scenarios()
    path = scenarios.get(name)
    if path is None:
        p = Path(name)
        if not p.is_file():
            raise InputError(f"scenario {name!r}: not a benchmark scenario ({', '.join(scenarios)}) "
                             "or a TOML file")
        path = p
    spec = load_scenario(path)
    return dataclasses.replace(spec, seed=int(seed))


def simulated_folder(work: Path, name: str, seed: int, progress: bool = False) -> Path:
    """The cached scenario folder of ``name`` at ``seed`` (simulated on first use)."""
    folder = work / f"{Path(name).stem}_s{seed}"
    if (folder / "truth.csv").is_file() and (folder / "video.mp4").is_file():
        return folder
    from logs.sim.simulate import simulate

    tmp = folder.with_name(folder.name + ".tmp")
    simulate(scenario_spec(name, seed), tmp, progress=progress)
    if folder.exists():
        raise InputError(f"{folder}: exists but is incomplete (no truth.csv/video.mp4); remove it")
    tmp.rename(folder)
    return folder


@dataclass(frozen=True, slots=True)
class TimeMask:
    """Frames captured in ``[start_s, end_s)`` get no fix (a map gap / featureless stretch)."""

    start_s: float
    end_s: float

    def covers(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


class MaskedLocalizer:
    """A localiser that answers ``NoFix(MAP_GAP)`` inside a time mask and defers elsewhere.

    Simulates a stretch without usable imagery (map gap or featureless ground) on any scenario
    without touching the replay: the navigator still asks for a fix every frame, and gets none.
    """

    def __init__(self, inner: Localizer, mask: TimeMask) -> None:
        from fusion.types import NoFixReason

        self.inner = inner
        self.mask = mask
        self.name = f"{inner.name}+mask[{mask.start_s:g},{mask.end_s:g})"
        self._reason = NoFixReason.MAP_GAP

    def locate(self, frame: CameraFrame, prior: LocalizerPrior) -> VisionFix | NoFix:
        if self.mask.covers(frame.t_s):
            return NoFix(frame.t_s, self._reason, "masked by the map-gap experiment")
        return self.inner.locate(frame, prior)


LocalizerWrap = Callable[[Localizer], Localizer]


def config_tag(config: FbnavConfig) -> str:
    """A file-name tag: the settings that differ from the defaults (``default`` when none) plus a
    hash of all configuration values, so a cache never outlives a change of the defaults."""
    from fusion.config import config_to_mapping

    def flat(m: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in m.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
        return out

    now, base = flat(config_to_mapping(config)), flat(config_to_mapping(FbnavConfig()))
    diff = [f"{k.split('.')[-1]}={now[k]:g}" if isinstance(now[k], float) else
            f"{k.split('.')[-1]}={now[k]}" for k in sorted(now) if now[k] != base[k]]
    import hashlib

    values = json.dumps(config_to_mapping(config), sort_keys=True, default=repr)
    digest = hashlib.sha1(values.encode()).hexdigest()[:8]
    return ("_".join(diff) if diff else "default") + f"-{digest}"


def run_path(work: Path, folder: Path, config: FbnavConfig, extra: str = "") -> Path:
    """The cached MCAP path of one replay of ``folder`` with ``config`` (plus an ``extra`` tag)."""
    tag = config_tag(config) + (f"_{extra}" if extra else "")
    return work / "runs" / f"{folder.name}_{tag}.mcap"


def replay_and_evaluate(folder: Path, config: FbnavConfig, out_mcap: Path, *,
                        wrap: LocalizerWrap | None = None, fresh: bool = False) -> dict[str, Any]:
    """Closed-loop replay of a scenario folder and its evaluation (cached next to the MCAP).

    Returns the :func:`logs.evaluate.evaluate` figures plus ``replay_cpu_s`` and the replay's
    counts (``replay``). ``wrap`` wraps the configured localiser (e.g. :class:`MaskedLocalizer`).
    """
    cache = out_mcap.with_suffix(".eval.json")
    if cache.is_file() and out_mcap.is_file() and not fresh:
        return dict(json.loads(cache.read_text(encoding="utf-8")))
    from logs.replay import ReplayInputs, make_localizer, replay
    from vision.camera import load_camera
    from vision.maps import load_map

    spec = json.loads((folder / "scenario.json").read_text(encoding="utf-8"))
    map_spec = _scenario_map(spec, folder)
    inputs = ReplayInputs.scenario(folder, map_spec)
    geo_map = load_map(map_spec)
    localizer = None
    if wrap is not None:
        if inputs.camera is None:
            raise InputError(f"{folder}: no camera.toml to build the localiser from")
        localizer = wrap(make_localizer(config, geo_map, load_camera(inputs.camera)))
    out_mcap.parent.mkdir(parents=True, exist_ok=True)
    cpu0 = time.process_time()
    result = replay(inputs, config, out_mcap, geo_map=geo_map, localizer=localizer)
    cpu = time.process_time() - cpu0
    figures = evaluate(out_mcap, folder / "truth.csv")
    figures["replay_cpu_s"] = cpu
    figures["replay"] = {"frames": result.frames_used, "fixes": result.vision_fixes,
                         "fused": result.fused, "rejected": result.rejected,
                         "duration_s": result.duration_s, "wall_s": result.wall_s}
    cache.write_text(json.dumps(figures, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return figures


def _scenario_map(spec: dict[str, Any], folder: Path) -> str:
    """The reference map a simulated folder was made with (from its ``scenario.json``)."""
    value = get(spec, "spec", "map") or get(spec, "map", "source")
    if not isinstance(value, str) or not value:
        raise InputError(f"{folder}/scenario.json: no map recorded")
    return value


def get(d: dict[str, Any] | None, *keys: str) -> Any:
    """``d[k1][k2]...`` or ``None`` where any level is missing / ``None``."""
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def fmt(value: Any, digits: int = 2) -> str:
    """A table cell: ``n/a`` for ``None``/non-finite, fixed digits for floats."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
