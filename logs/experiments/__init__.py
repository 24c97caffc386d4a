"""Experiments behind ``fbnav experiment NAME``: pure functions of their inputs (scenario, config,
seeds) that return result records, plus the CLI glue that prints them and writes docs tables.

Each module here that defines ``add_parser(subparsers)`` becomes one ``fbnav experiment`` subcommand.
"""
