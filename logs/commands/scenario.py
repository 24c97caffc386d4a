"""``fbnav scenario list|check``: the committed benchmark scenarios and the usable-footprint rule."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fusion.errors import InputError
from logs.sim.scenario import benchmark_scenarios, load_scenario
from logs.sim.simulate import plan_simulation


def resolve_scenario(name_or_path: str) -> Path:
    """A benchmark scenario by name, or a scenario TOML path."""
    known = benchmark_scenarios()
    if name_or_path in known:
        return known[name_or_path]
    p = Path(name_or_path)
    if p.is_file():
        return p
    raise InputError(f"unknown scenario {name_or_path!r}; known: {', '.join(known)}")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("scenario", help="list benchmark scenarios or check one's usable footprint")
    ssub = p.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    ls = ssub.add_parser("list", help="the committed benchmark scenarios")
    ls.set_defaults(func=run_list)
    chk = ssub.add_parser("check", help="plan a scenario (no rendering) and apply the usable rule")
    chk.add_argument("scenario", help="benchmark scenario name or TOML path")
    chk.add_argument("--json", action="store_true", help="print JSON")
    chk.set_defaults(func=run_check)


def run_list(args: argparse.Namespace) -> int:
    for name, path in benchmark_scenarios().items():
        spec = load_scenario(path)
        what = Path(spec.flight).name if spec.flight else f"{spec.pattern} {spec.duration_s:.0f} s"
        print(f"{name:28s} {what:50s} appearance={spec.appearance} seed={spec.seed}")
    return 0


def run_check(args: argparse.Namespace) -> int:
    spec = load_scenario(resolve_scenario(args.scenario))
    plan = plan_simulation(spec)
    result = {
        "scenario": spec.name,
        "frames": int(plan.frame_t_s.size),
        "usable_fraction": plan.usable_fraction,
        "mean_valid_fraction": float(plan.frame_valid.mean()),
        "usable": plan.usable_fraction >= 0.9,
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{spec.name}: {result['frames']} frames, {100 * plan.usable_fraction:.1f} % with "
              f">= 80 % valid footprint (rule: >= 90 %) -> {'usable' if result['usable'] else 'NOT usable'}")
    return 0 if result["usable"] else 1
