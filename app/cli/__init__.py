"""The ``lumistage`` command line.

Each ``cmd_<name>.py`` module in this package adds one subcommand through
``register(subparsers)``; ``main`` finds them, so a new command is a new module.
Modules import the heavy pipeline (torch, cv2) inside their run functions, so
``lumistage --help`` stays fast.
"""
