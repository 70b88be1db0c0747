"""``lumistage studio [--self-test DIR]``: the desktop studio (also what plain ``lumistage`` opens)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "studio", help="open the studio (the default command)",
        description="Open the Lumistage studio, connected to the virtual rig unless the remembered "
        "device is another one.")
    parser.add_argument("--self-test", metavar="DIR",
                        help="click through connect, model, capture, reconstruct, preview and export on "
                        "the virtual rig, save a screenshot of every panel to DIR, print READY, exit")
    parser.add_argument("--rig", choices=("mini", "kang2018"), default="mini",
                        help="with --self-test: the virtual rig clicked through (default mini; kang2018 "
                        "loads kang2018-32 and captures at binning 16)")
    parser.add_argument("--no-connect", action="store_true", help="do not connect to the device on start")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.self_test:
        from app.studio.self_test import run_self_test

        return run_self_test(args.self_test, rig=args.rig)
    from app.studio.application import run_studio

    return run_studio(connect_virtual=not args.no_connect)
