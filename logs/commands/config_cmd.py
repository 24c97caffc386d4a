"""``fbnav config show [--config FILE]``: print the effective configuration with every default documented."""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.config import FbnavConfig, config_from_toml, config_to_toml
from fusion.errors import InputError


def load_config_file(path: str | None) -> FbnavConfig:
    """The run configuration from a TOML file, or the defaults when ``path`` is None."""
    if path is None:
        return FbnavConfig()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{p}: cannot read config ({exc.strerror})") from None
    return config_from_toml(text, str(p))


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("config", help="show the effective configuration")
    csub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = csub.add_parser("show", help="print the effective configuration as commented TOML")
    show.add_argument("--config", help="TOML file overriding the defaults")
    show.set_defaults(func=run_show)


def run_show(args: argparse.Namespace) -> int:
    print(config_to_toml(load_config_file(args.config)), end="")
    return 0
