"""``lumistage bench`` subcommands, one module per benchmark (``register(sub)`` in each).

Each wraps the measurement module of the same name in :mod:`pipeline.bench`: arguments
and printing here, the measuring there.
"""
