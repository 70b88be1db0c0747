"""Entry point of the ``lumistage`` command: subcommands, and errors as one clear line."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import traceback

import app.cli as cli_package
from app.cli.common import discover
from pipeline.errors import LumistageError

PROG = "lumistage"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Lumistage: capture spatially varying anisotropic reflectance with learned "
        "lighting patterns (Kang et al. 2018). With no command, opens the studio.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in discover(cli_package, "cmd_"):
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args_list = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if not args_list and "studio" in parser._subparsers._group_actions[0].choices:  # type: ignore[union-attr]
        args_list = ["studio"]
    args = parser.parse_args(args_list)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    from pipeline.allocator import keep_freed_memory

    keep_freed_memory()
    try:
        code = args.func(args)
    except LumistageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except OSError as exc:  # a full disk, a missing folder, a permission: the OS says it well
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # the last line of defence: one readable line, no traceback
        if os.environ.get("LUMISTAGE_DEBUG"):
            traceback.print_exc()
        print(f"{PROG}: internal error: {type(exc).__name__}: {exc} "
              "(set LUMISTAGE_DEBUG=1 to see the traceback)", file=sys.stderr)
        return 1
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
