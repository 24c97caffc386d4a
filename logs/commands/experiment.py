"""``fbnav experiment NAME``: reproducible experiments (every module of :mod:`logs.experiments`
that defines ``add_parser(subparsers)`` is one subcommand, listed in name order)."""

from __future__ import annotations

import argparse
import importlib
import pkgutil

import logs.experiments


def experiment_modules() -> list[str]:
    """Names of the experiment modules that register a subcommand."""
    names = []
    for info in sorted(pkgutil.iter_modules(logs.experiments.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"logs.experiments.{info.name}")
        if hasattr(module, "add_parser"):
            names.append(info.name)
    return names


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("experiment", help="reproducible experiments (simulated; tables for docs/results.md)")
    esub = p.add_subparsers(dest="experiment_command", metavar="NAME", required=True)
    for name in experiment_modules():
        importlib.import_module(f"logs.experiments.{name}").add_parser(esub)
