"""``lumistage bench ...``: benchmarks that print figures (never run as tests).

Each ``bench_<name>.py`` module in this package adds one benchmark via ``register``.
"""

from __future__ import annotations

import argparse

import app.cli as cli_package
from app.cli.common import discover


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="benchmarks that print speed figures",
                                   description="Benchmarks. Each prints its figures; add --json "
                                   "where offered for machine-readable output.")
    sub = parser.add_subparsers(dest="bench_command", metavar="BENCHMARK", required=True)
    for module in discover(cli_package, "bench_"):
        module.register(sub)
