"""``fbnav recover RUN.mcap [--out FIXED.mcap]``: salvage a recording whose writer was killed.

Every complete chunk (the recorder closes one at least every second) and the metadata are
rewritten into an ordinary, indexed MCAP (default ``RUN.recovered.mcap``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from logs.mcap_io import recover_mcap


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("recover", help="salvage a truncated MCAP recording (killed replay)")
    p.add_argument("mcap", help="the damaged recording")
    p.add_argument("--out", help="output file (default: RUN.recovered.mcap)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    src = Path(args.mcap)
    out = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    report = recover_mcap(src, out)
    state = "complete file" if report.complete else (
        f"truncated, {report.trailing_bytes} trailing byte(s) of an unfinished record dropped")
    print(f"{src}: {state}; {report.messages} messages in {report.chunks} chunks, "
          f"{report.bad_chunks} damaged chunk(s) skipped, {report.metadata} metadata record(s)")
    print(f"written to {out}")
    return 0
