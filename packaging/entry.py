"""Entry point of the frozen program: the same ``lumistage`` command as the installed script.

PyInstaller starts here (packaging/lumistage.spec). Subcommands are found with
pkgutil.iter_modules over app.cli, which works frozen because the spec collects every
app.cli submodule into the archive and PyInstaller's pkgutil hook lists them.
"""

from __future__ import annotations

import multiprocessing
import sys

if __name__ == "__main__":
    multiprocessing.freeze_support()  # a frozen child process must not re-run the CLI
    from app.cli.main import main

    sys.exit(main())
