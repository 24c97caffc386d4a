"""The ``fbnav`` command line: one entry point, one module per subcommand in :mod:`logs.commands`.

Exit codes: 0 success, 2 bad input (a one-line message on stderr), 3 "no fix" (``locate``),
1 unexpected internal error. Each subcommand module exposes ``add_parser(subparsers)`` which
registers its parser and sets ``func`` to a callable ``(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from collections.abc import Sequence

from fusion.errors import FbnavError

# Subcommand modules under logs.commands, in the order ``fbnav --help`` lists them.
COMMANDS = (
    "demo", "simulate", "locate", "replay", "evaluate", "experiment", "recover", "calibrate", "link",
    "scenario", "map_cmd", "export", "bench", "config_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fbnav",
        description="Feature-based navigation for fixed-wing UAVs without GPS.",
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"logs.commands.{name}")
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from importlib.metadata import version

        print(f"fbnav {version('fbnav')}")
        return 0
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    warnings.showwarning = lambda msg, *a, **k: print(f"fbnav: warning: {msg}", file=sys.stderr)
    try:
        return int(args.func(args))
    except FbnavError as exc:
        print(f"fbnav: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fbnav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
