"""``fbnav experiment paper``: the paper's open- and closed-loop experiments, side by side (simulated).

The paper (§VI) runs its localiser over one 25 s stretch of logged flight — 125 log entries at
0.2 s — twice: **open loop**, each step starting from the true position of the previous entry
("operating with accurate information which is 0.2 second before the current point", mean error
6.68 m; also run at 1.0 s), and **closed loop**, each step starting from its own previous result
("using the result of previous calculation as the input for the next calculation", mean 7.75 m,
error growing with time). Attitude, heading and altitude come from the flight log's sensors.

Here, on a simulated flight (:func:`logs.sim.simulate.plan_simulation`; frames rendered with
``render_frames(indices=...)`` only for the window, per appearance level):

- **Window** (:func:`select_window`): the ``duration_s`` stretch ending before ``before_s`` (the
  ALFA engine failure at 116 s) with the largest share of frames whose true footprint is >= 80 %
  on valid imagery (ties: the larger worst-frame share, then the larger mean share, then the
  earliest). GPS is denied from the window start, so the simulated AHRS yaw drifts from there as
  it would after a GPS loss (identical sensor data for both loops, as in the paper).
- **Steps** every ``step_s`` (0.2 s: 125 steps, 1.0 s: 25 steps over the same frames).
- **Prior of step k** (:func:`run_protocol`): position = the *anchor*, i.e. the true position at
  step k-1 (open loop) or the loop's own latest estimate (closed loop). Open loop: its sigma is
  ``hypot(anchor sigma, tas * (t_k - t_anchor))`` — the distance the aircraft can have flown
  since, from the measured airspeed — with anchor sigma ``prior_sigma_m`` for truth.
- **Closed loop, ``carry``** — how the loop's own estimate is brought to the next step. The paper:
  "the input to the system will depend on the measurement taken by on board sensor as well as the
  location at the previous time step"; its inputs include airspeed and heading. ``airspeed``
  (default) moves the anchor by the measured airspeed along the AHRS yaw and pitch (trapezoid
  between consecutive steps; no wind: the localiser alone has no wind estimate), and the sigma
  grows as ``hypot(anchor sigma, w * (t_k - t_anchor))`` with ``w`` = the config's
  ``filter.initial_wind_sigma_mps`` (the unknown wind; 5 m/s by default). ``hold`` (session 1-3's
  protocol) keeps the anchor where the last result was and grows the sigma with the full airspeed.
  Anchor sigma: the fix's own ``eph_m`` (at least ``prior_sigma_m``); the sigma is capped at
  ``max_prior_sigma_m`` (50 m: a ~150 m search radius; wider searches after long runs of misses
  only cost time and memory). Attitude and height: the simulated AHRS and baro at the capture
  time (never the truth), sigmas from the config's ``sensors``.
- **A failed registration** in closed loop keeps the anchor (carried on by dead reckoning with
  ``airspeed``, held with ``hold``) and the search widens with the time since the last fix; in
  open loop it has no estimate. Both count as misses in the fix rate when the frame is eligible.
- **Scores**: open loop over the fixes (error of each fix); closed loop over every step (the held
  position counts), plus the least-squares slope of the error against time. Fix rate with the
  denominator from truth (frames with >= 80 % of the true footprint on valid imagery). Time per
  registration: process CPU ms (``time.process_time``) around ``locate``.
- **Matchers**: the robust one (:class:`vision.localize.robust.RobustLocalizer`, as
  ``logs.replay.make_localizer`` builds it) and the paper's
  (:class:`vision.localize.paper.PaperLocalizer`) with its centroid window derived from the step
  (``step_m`` = median measured true airspeed x ``step_s``; the paper's premise).

Pure parts: :func:`select_window`, :func:`run_protocol`, :func:`summarise_run`,
:func:`paper_experiment` (scenario, levels, config -> result records). The CLI prints and writes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from fusion.config import FbnavConfig
from fusion.errors import InputError
from fusion.localizer import LocalizerPrior
from fusion.metrics import error_slope_mps
from fusion.types import CameraFrame, NoFix, VisionFix
from logs.experiments._common import (
    ELIGIBLE_VALID_FRACTION,
    FrameCase,
    fmt,
    frame_cases,
    load_spec,
    markdown_table,
    prior_for,
    timed_locate,
    with_appearance,
    with_gps_denied_from,
)
from logs.sim.scenario import APPEARANCE_LEVELS, REPO_ROOT, ScenarioSpec

LOOPS = ("open", "closed")
CARRIES = ("airspeed", "hold")
MATCHERS = ("robust", "paper")
BEGIN = "<!-- experiment:paper:begin -->"
END = "<!-- experiment:paper:end -->"
PAPER_MEAN_M = {("open", 0.2): 6.68, ("closed", 0.2): 7.75}
"""The paper's reported mean errors (§VI); it gives no mean for the 1.0 s runs."""
TARGET = {"closed_mean_m": 3.0, "closed_slope_mps": 0.01, "open_mean_m": 2.0, "open_fix_rate": 0.95}
"""Issue 3 targets for the robust matcher."""

Locate = Callable[[CameraFrame, LocalizerPrior], VisionFix | NoFix]


# --------------------------------------------------------------------------------------------------
# Window and steps
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Window:
    """Frames ``first..last`` (inclusive) spanning ``t0_s..t1_s``; footprint figures over them."""

    first: int
    last: int
    t0_s: float
    t1_s: float
    usable_share: float
    min_valid: float
    mean_valid: float


def select_window(frame_t_s: ArrayLike, frame_valid: ArrayLike, duration_s: float = 25.0,
                  before_s: float = 116.0) -> Window:
    """The ``duration_s`` window ending at or before ``before_s`` with the most usable frames.

    Score, lexicographic: share of frames with >= 80 % valid true footprint, then the worst frame's
    share, then the mean share; the earliest window wins ties. Raises InputError when no window of
    that length fits.
    """
    t = np.asarray(frame_t_s, dtype=float)
    v = np.asarray(frame_valid, dtype=float)
    if t.ndim != 1 or t.shape != v.shape or t.size < 2:
        raise InputError("select_window: need matching 1-D frame times and validity (>= 2 frames)")
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise InputError(f"select_window: duration {duration_s} s must be positive")
    best: tuple[tuple[float, float, float], Window] | None = None
    eps = 1e-6
    for i in range(t.size):
        j = int(np.searchsorted(t, t[i] + duration_s - eps, side="left"))
        if j >= t.size or t[j] > before_s + eps:
            break
        seg = v[i:j + 1]
        score = (round(float(np.mean(seg >= ELIGIBLE_VALID_FRACTION)), 9), float(seg.min()),
                 float(seg.mean()))
        if best is None or score > best[0]:
            best = (score, Window(i, j, float(t[i]), float(t[j]), *score))
    if best is None:
        raise InputError(f"no {duration_s:g} s window of frames ends before {before_s:g} s "
                         f"(frames {t[0]:.1f}..{t[-1]:.1f} s)")
    return best[1]


def step_stride(frame_t_s: ArrayLike, step_s: float) -> int:
    """Frames per step (the step must be a whole number of frame periods)."""
    t = np.asarray(frame_t_s, dtype=float)
    period = float(np.median(np.diff(t)))
    k = step_s / period
    if step_s <= 0 or abs(k - round(k)) > 1e-3 or round(k) < 1:
        raise InputError(f"step {step_s} s is not a whole number of frame periods ({period:.3f} s)")
    return int(round(k))


# --------------------------------------------------------------------------------------------------
# The protocol
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class StepRecord:
    """One step: where it searched, what it returned, and its error against the truth (m)."""

    step: int
    index: int
    t_s: float
    eligible: bool
    prior_north_m: float
    prior_east_m: float
    prior_sigma_m: float
    fixed: bool
    reason: str
    est_north_m: float
    est_east_m: float
    error_m: float
    eph_m: float
    inliers: int
    cpu_ms: float
    wall_ms: float


def _dr_velocity_ne(c: FrameCase) -> tuple[float, float]:
    """Ground velocity (m/s north, east) from the measured airspeed along the AHRS yaw and pitch,
    no wind."""
    v = c.tas_mps * math.cos(c.pitch_rad)
    return v * math.cos(c.yaw_rad), v * math.sin(c.yaw_rad)


def run_protocol(cases: Sequence[FrameCase], locate: Locate, loop: str,
                 sensor_sigmas: tuple[float, float, float, float],
                 prior_sigma_m: float = 2.0,
                 max_prior_sigma_m: float = 50.0, carry: str = "airspeed",
                 carry_sigma_mps: float = 5.0) -> tuple[StepRecord, ...]:
    """Step through ``cases`` (``cases[0]`` is the known start) in ``loop`` ("open" / "closed").

    ``sensor_sigmas`` = (roll rad, pitch rad, yaw rad, height m) for the prior's ``sigma_*``;
    the prior's position sigma is capped at ``max_prior_sigma_m``. ``carry`` ("airspeed" /
    "hold") and ``carry_sigma_mps`` (the sigma growth of an airspeed-carried anchor, m/s): how the
    closed loop brings its estimate to the next step (module docstring; open loop ignores them).
    Returns one record per step ``k = 1..len(cases)-1`` (see the module docstring).
    """
    if loop not in LOOPS:
        raise InputError(f"loop {loop!r} is not one of {', '.join(LOOPS)}")
    if carry not in CARRIES:
        raise InputError(f"carry {carry!r} is not one of {', '.join(CARRIES)}")
    if not (math.isfinite(carry_sigma_mps) and carry_sigma_mps >= 0.0):
        raise InputError(f"carry sigma {carry_sigma_mps} m/s must be finite and >= 0")
    if len(cases) < 2:
        raise InputError("run_protocol: need a start frame and at least one step")
    if not 0.0 < prior_sigma_m <= max_prior_sigma_m:
        raise InputError(f"prior sigma {prior_sigma_m} m must be positive and at most the cap "
                         f"{max_prior_sigma_m} m")
    c0 = cases[0]
    anchor = (c0.true_north_m, c0.true_east_m, prior_sigma_m, c0.t_s)
    out: list[StepRecord] = []
    for k in range(1, len(cases)):
        c = cases[k]
        if loop == "open":
            p = cases[k - 1]
            anchor = (p.true_north_m, p.true_east_m, prior_sigma_m, p.t_s)
        elif carry == "airspeed":  # dead-reckon the anchor from the previous step to this one
            p = cases[k - 1]
            (vn0, ve0), (vn1, ve1) = _dr_velocity_ne(p), _dr_velocity_ne(c)
            dt = c.t_s - p.t_s
            anchor = (anchor[0] + 0.5 * (vn0 + vn1) * dt, anchor[1] + 0.5 * (ve0 + ve1) * dt,
                      anchor[2], anchor[3])
        an, ae, asig, at = anchor
        growth = carry_sigma_mps if loop == "closed" and carry == "airspeed" else c.tas_mps
        sigma = min(math.hypot(asig, growth * (c.t_s - at)), max_prior_sigma_m)
        prior = prior_for(c, an, ae, sigma, *sensor_sigmas)
        result, cpu_ms, wall_ms = timed_locate(locate, c.frame, prior)
        fixed = isinstance(result, VisionFix)
        if isinstance(result, VisionFix):
            en, ee, eph = result.north_m, result.east_m, result.eph_m
            if loop == "closed":
                anchor = (en, ee, max(eph, prior_sigma_m), c.t_s)
        elif loop == "closed":
            en, ee, eph = an, ae, math.nan
        else:
            en = ee = eph = math.nan
        err = math.hypot(en - c.true_north_m, ee - c.true_east_m) if math.isfinite(en) \
            else math.nan
        out.append(StepRecord(k, c.index, c.t_s, c.eligible, an, ae, sigma, fixed,
                              "fix" if fixed else str(getattr(result, "reason", "")), en, ee,
                              err, eph, result.quality.inliers, cpu_ms, wall_ms))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class RunSummary:
    """Scores of one (level, matcher, step, loop) run; errors in m, slope m/s, CPU ms."""

    level: str
    matcher: str
    step_s: float
    loop: str
    steps: int
    fixes: int
    eligible: int
    fix_rate: float
    mean_m: float
    median_m: float
    max_m: float
    slope_mps: float
    final_m: float
    cpu_ms_median: float
    cpu_ms_p95: float


def summarise_run(records: Sequence[StepRecord], level: str, matcher: str, step_s: float,
                  loop: str) -> RunSummary:
    """Scores of one run (module docstring): NaN where there is nothing to score, never raises."""
    elig = [r for r in records if r.eligible]
    rate = sum(r.fixed for r in elig) / len(elig) if elig else math.nan
    scored = [r for r in records if math.isfinite(r.error_m)]
    err = np.array([r.error_m for r in scored])
    cpu = np.array([r.cpu_ms for r in records])
    nan = math.nan
    stats = (float(err.mean()), float(np.median(err)), float(err.max())) if err.size else (
        nan, nan, nan)
    slope = error_slope_mps([r.t_s for r in scored], err) if loop == "closed" and err.size else nan
    final = float(records[-1].error_m) if records else nan
    return RunSummary(level, matcher, float(step_s), loop, len(records),
                      sum(r.fixed for r in records), len(elig), rate, *stats, slope, final,
                      float(np.median(cpu)) if cpu.size else nan,
                      float(np.percentile(cpu, 95)) if cpu.size else nan)


# --------------------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PaperResult:
    """Everything the experiment measured (picklable); ``records[(level, matcher, step, loop)]``."""

    scenario: str
    seed: int
    window: Window
    runs: tuple[RunSummary, ...]
    records: dict[tuple[str, str, float, str], tuple[StepRecord, ...]]


def make_matchers(plan: Any, config: FbnavConfig, matchers: Sequence[str],
                  step_s: float, tas_mps: float) -> dict[str, Locate]:
    """The localisers of one step size: robust as replay builds it, paper with ``step_m``."""
    from logs.replay import make_localizer
    from vision.localize.paper import PaperLocalizer, PaperTolerances

    out: dict[str, Locate] = {}
    for m in matchers:
        if m == "robust":
            cfg = dataclasses.replace(config, vision=dataclasses.replace(config.vision,
                                                                         matcher="robust"))
            out[m] = make_localizer(cfg, plan.geo_map, plan.camera).locate
        elif m == "paper":
            tol = PaperTolerances(step_m=max(tas_mps * step_s, 0.5))
            out[m] = PaperLocalizer(plan.geo_map, plan.camera, config.vision, tol).locate
        else:
            raise InputError(f"matcher {m!r} is not one of {', '.join(MATCHERS)}")
    return out


def paper_experiment(spec: ScenarioSpec, config: FbnavConfig,
                     levels: Sequence[str] = APPEARANCE_LEVELS,
                     matchers: Sequence[str] = MATCHERS, steps_s: Sequence[float] = (0.2, 1.0),
                     duration_s: float = 25.0, before_s: float = 116.0,
                     prior_sigma_m: float = 2.0, max_prior_sigma_m: float = 50.0,
                     progress: Callable[[str], None] | None = None,
                     carry: str = "airspeed") -> PaperResult:
    """Run the paper's protocol on ``spec`` (module docstring); deterministic for given inputs.
    The airspeed carry's sigma growth is ``config.filter.initial_wind_sigma_mps``."""
    from logs.sim.simulate import plan_simulation

    bad = [lv for lv in levels if lv not in APPEARANCE_LEVELS]
    if bad:
        raise InputError(f"appearance level(s) {', '.join(bad)} not in {', '.join(APPEARANCE_LEVELS)}")
    plan = plan_simulation(spec)
    window = select_window(plan.frame_t_s, plan.frame_valid, duration_s, before_s)
    plan = with_gps_denied_from(plan, window.t0_s)
    s = config.sensors
    sig = (math.radians(s.attitude_sigma_deg), math.radians(s.attitude_sigma_deg),
           math.radians(s.yaw_sigma_deg), s.height_sigma_m)
    idx = list(range(window.first, window.last + 1))
    strides = {st: step_stride(plan.frame_t_s, st) for st in steps_s}
    runs: list[RunSummary] = []
    records: dict[tuple[str, str, float, str], tuple[StepRecord, ...]] = {}
    locators: dict[float, dict[str, Locate]] = {}
    for level in levels:
        cases = frame_cases(with_appearance(plan, level), idx)
        tas = float(np.median([c.tas_mps for c in cases]))
        for st, stride in strides.items():
            if st not in locators:
                locators[st] = make_matchers(plan, config, matchers, st, tas)
            sub = cases[::stride]
            for m, locate in locators[st].items():
                for loop in LOOPS:
                    rec = run_protocol(sub, locate, loop, sig, prior_sigma_m, max_prior_sigma_m,
                                       carry, config.filter.initial_wind_sigma_mps)
                    records[(level, m, float(st), loop)] = rec
                    runs.append(summarise_run(rec, level, m, st, loop))
                    if progress is not None:
                        progress(_summary_line(runs[-1]))
        del cases
    return PaperResult(spec.name, spec.seed, window, tuple(runs), records)


# --------------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------------


def _summary_line(r: RunSummary) -> str:
    return (f"{r.level:9s} {r.matcher:6s} {r.step_s:.1f} s {r.loop:6s}: mean {fmt(r.mean_m)} m, "
            f"median {fmt(r.median_m)} m, max {fmt(r.max_m)} m, slope {fmt(r.slope_mps, 3)} m/s, "
            f"fix rate {fmt(r.fix_rate)} ({r.fixes}/{r.steps}), CPU {fmt(r.cpu_ms_median, 0)} / "
            f"{fmt(r.cpu_ms_p95, 0)} ms")


def results_markdown(result: PaperResult, command: str) -> str:
    """The docs block: a table of every run beside the paper's figures, targets, the command."""
    w = result.window
    head = ["appearance", "matcher", "step", "loop", "steps", "mean / median / max error m",
            "slope m/s", "fix rate", "CPU ms per registration (median / p95)", "paper (mean)"]
    rows = []
    for r in result.runs:
        paper = PAPER_MEAN_M.get((r.loop, round(r.step_s, 1)))
        rows.append([r.level, r.matcher, f"{r.step_s:g} s", r.loop, str(r.steps),
                     f"{fmt(r.mean_m)} / {fmt(r.median_m)} / {fmt(r.max_m)}",
                     fmt(r.slope_mps, 3), f"{fmt(r.fix_rate)} ({r.fixes} fixes)",
                     f"{fmt(r.cpu_ms_median, 0)} / {fmt(r.cpu_ms_p95, 0)}",
                     "-" if paper is None else f"{paper:.2f} m (real flight)"])
    lines = [
        "## The paper's experiments, side by side (simulated)", "",
        f"Scenario `{result.scenario}` (seed {result.seed}), window {w.t0_s:.1f}–{w.t1_s:.1f} s "
        f"(frames {w.first}–{w.last}; {100 * w.usable_share:.0f} % of its frames have >= 80 % of "
        f"the true footprint on valid imagery, worst frame {100 * w.min_valid:.0f} %), GPS denied "
        "from the window start. Open loop: each step searches from the true previous position; "
        "closed loop: from its own previous result, carried to the step's time as `--carry` says "
        "(airspeed: by the measured airspeed and heading, no wind; hold: held), also through a "
        "failed registration. Open-loop "
        "errors are over the fixes, closed-loop errors over every step. **All numbers simulated**; "
        "the paper's are from a real flight with a real camera.", "",
        "```bash", command, "```", "", markdown_table(head, rows), ""]
    lines += _target_lines(result)
    return "\n".join(lines)


def _target_lines(result: PaperResult) -> list[str]:
    out = ["Targets (robust matcher; issue 3):", ""]
    for r in result.runs:
        if r.matcher != "robust" or round(r.step_s, 1) != 0.2:
            continue
        if r.loop == "closed":
            ok = r.mean_m <= TARGET["closed_mean_m"] and r.slope_mps <= TARGET["closed_slope_mps"]
            out.append(f"- `{r.level}` closed loop: mean {fmt(r.mean_m)} m (<= 3), slope "
                       f"{fmt(r.slope_mps, 3)} m/s (<= 0.01) — {'met' if ok else '**missed**'}")
        else:
            ok = r.mean_m <= TARGET["open_mean_m"] and r.fix_rate >= TARGET["open_fix_rate"]
            out.append(f"- `{r.level}` open loop: mean {fmt(r.mean_m)} m (<= 2), fix rate "
                       f"{fmt(r.fix_rate)} (>= 0.95) — {'met' if ok else '**missed**'}")
    return out + [""]


def replace_block(text: str, content: str, begin: str = BEGIN, end: str = END) -> str:
    """``text`` with the lines between ``begin`` and ``end`` replaced by ``content``.

    Without both markers the block is appended at the end (after one blank line). Everything
    outside the markers is kept byte for byte; applying it twice gives the same text.
    """
    block = f"{begin}\n{content.rstrip(chr(10))}\n{end}"
    i = text.find(begin)
    j = text.find(end, i + len(begin)) if i >= 0 else -1
    if i >= 0 and j >= 0:
        return text[:i] + block + text[j + len(end):]
    if i >= 0 or text.find(end) >= 0:
        raise InputError(f"the docs have only one of the markers {begin} / {end}")
    if not text:
        return block + "\n"
    return text + ("\n" if text.endswith("\n") else "\n\n") + block + "\n"


def write_docs(path: str | Path, content: str) -> Path:
    """Replace (or append) the experiment's block in the markdown file ``path``."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8") if p.exists() else ""  # newlines kept as they are
        p.write_bytes(replace_block(text, content).encode("utf-8"))
    except OSError as exc:
        raise InputError(f"{p}: cannot update the docs ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not UTF-8 text") from None
    return p


def write_png(result: PaperResult, path: str | Path) -> Path:
    """Error against time, one panel per (step, loop), one line per (level, matcher)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = sorted({k[2] for k in result.records})
    fig, axes = plt.subplots(len(steps), 2, figsize=(12, 3.6 * len(steps)), squeeze=False,
                             sharex=True)
    colours = dict(zip(APPEARANCE_LEVELS, ("tab:green", "tab:blue", "tab:orange", "tab:red"),
                       strict=True))
    for (level, matcher, st, loop), rec in sorted(result.records.items()):
        ax = axes[steps.index(st)][LOOPS.index(loop)]
        t = [r.t_s for r in rec if math.isfinite(r.error_m)]
        e = [max(r.error_m, 0.02) for r in rec if math.isfinite(r.error_m)]
        ax.plot(t, e, "-" if matcher == "robust" else "--", color=colours.get(level, "k"),
                marker="." if loop == "open" else None, lw=1.2, ms=3,
                label=f"{matcher}, {level}")
    for i, st in enumerate(steps):
        for j, loop in enumerate(LOOPS):
            ax = axes[i][j]
            paper = PAPER_MEAN_M.get((loop, round(st, 1)))
            if paper is not None:
                ax.axhline(paper, color="grey", lw=0.8, ls=":", label=f"paper mean {paper} m")
            ax.set_yscale("log")
            ax.set_ylim(bottom=0.02)
            ax.set_title(f"{loop} loop, {st:g} s steps (simulated)")
            ax.set_ylabel("horizontal error (m, log)")
            ax.grid(True, alpha=0.3)
    axes[-1][0].set_xlabel("time (s)")
    axes[-1][1].set_xlabel("time (s)")
    axes[0][1].legend(fontsize=7, ncol=2)
    fig.suptitle(f"{result.scenario}: the paper's protocol, both matchers (SIMULATED)")
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("paper", help="the paper's open/closed-loop protocol, both matchers, every "
                       "appearance level (simulated)")
    p.add_argument("--scenario", default="alfa_turku_perturbed",
                   help="benchmark name or scenario TOML (default alfa_turku_perturbed; its "
                   "appearance is replaced by each --levels value)")
    p.add_argument("--seed", type=int, default=None,
                   help="simulation seed instead of the scenario's own (its own, e.g. 101 for "
                   "ALFA, was used while developing; others are unseen)")
    p.add_argument("--levels", nargs="+", default=list(APPEARANCE_LEVELS),
                   choices=APPEARANCE_LEVELS, help="appearance levels (default all)")
    p.add_argument("--matchers", nargs="+", default=list(MATCHERS), choices=MATCHERS)
    p.add_argument("--steps", nargs="+", type=float, default=[0.2, 1.0], help="step sizes, s")
    p.add_argument("--duration", type=float, default=25.0, help="window length, s (default 25)")
    p.add_argument("--before", type=float, default=116.0,
                   help="window ends before this time, s (default 116: ALFA engine failure)")
    p.add_argument("--prior-sigma", type=float, default=2.0,
                   help="sigma of a known (true) position, m (default 2)")
    p.add_argument("--max-prior-sigma", type=float, default=50.0,
                   help="cap of the search prior's sigma after misses, m (default 50)")
    p.add_argument("--carry", choices=CARRIES, default="airspeed",
                   help="closed loop: carry the last estimate to the next step by the measured "
                   "airspeed and heading (default) or hold it (the protocol of sessions 1-3)")
    p.add_argument("--config", help="run configuration TOML")
    p.add_argument("--json", help="write every run summary and step record as JSON here")
    p.add_argument("--png", help="write the error-vs-time figure here")
    p.add_argument("--write-docs", nargs="?", const=str(REPO_ROOT / "docs" / "results.md"),
                   default=None, metavar="PATH",
                   help="replace the experiment block in PATH (default docs/results.md)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from logs.commands.config_cmd import load_config_file

    config = load_config_file(args.config)
    spec = load_spec(args.scenario)
    if args.seed is not None:
        spec = dataclasses.replace(spec, seed=args.seed)
    result = paper_experiment(spec, config, args.levels, args.matchers, args.steps,
                              args.duration, args.before, args.prior_sigma,
                              args.max_prior_sigma, progress=lambda line: print(line, flush=True),
                              carry=args.carry)
    command = " ".join([
        f"fbnav experiment paper --scenario {args.scenario}"
        + (f" --seed {args.seed}" if args.seed is not None else ""),
        f"--levels {' '.join(args.levels)}",
        f"--matchers {' '.join(args.matchers)}", f"--steps {' '.join(f'{x:g}' for x in args.steps)}",
        f"--duration {args.duration:g} --before {args.before:g}",
        f"--prior-sigma {args.prior_sigma:g} --max-prior-sigma {args.max_prior_sigma:g}",
        f"--carry {args.carry}"]
        + ([f"--config {args.config}"] if args.config else []))
    text = results_markdown(result, command)
    print()
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps({
            "window": dataclasses.asdict(result.window),
            "runs": [dataclasses.asdict(r) for r in result.runs],
            "records": {"|".join(map(str, k)): [dataclasses.asdict(r) for r in v]
                        for k, v in result.records.items()}}, indent=1), encoding="utf-8")
    if args.png:
        print(f"figure: {write_png(result, args.png)}")
    if args.write_docs:
        print(f"docs: {write_docs(args.write_docs, text)}")
    return 0
