"""``lumistage open MAPS``: open an SVBRDF maps folder straight into the studio's Preview."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("open", help="open a maps folder in the studio's Preview",
                                   description="Open an SVBRDF maps folder (lumistage-maps) in the "
                                   "studio's Preview: relight it, look at its maps, export it.")
    parser.add_argument("maps", help="maps folder (with maps.json)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from pipeline.maps.svbrdf import load_maps

    load_maps(Path(args.maps))  # a bad folder is one clear line before any window opens
    from app.studio.application import run_studio

    return run_studio(maps=args.maps, connect_virtual=False)
