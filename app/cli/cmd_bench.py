"""``lumistage bench ...``: benchmarks that print figures (never run as tests).

Each module of :mod:`app.cli.bench` adds one benchmark via ``register``; the measuring
itself lives in the module of the same name in :mod:`pipeline.bench`.
"""

from __future__ import annotations

import argparse

import app.cli.bench as bench_package
from app.cli.common import discover


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="benchmarks that print speed figures",
                                   description="Benchmarks. Each prints its figures; add --json "
                                   "where offered for machine-readable output.")
    sub = parser.add_subparsers(dest="bench_command", metavar="BENCHMARK", required=True)
    for module in discover(bench_package, ""):
        module.register(sub)
