"""Which pipeline parts this build has, so a panel says plainly what it cannot do yet.

The studio drives ``pipeline/``; it never reimplements a stage. When a stage's module is not
installed (a partial build, a part still being written) the panel that needs it shows which
module is missing instead of pretending, and the click-through reports it.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

from pipeline.errors import LumistageError


class MissingPartError(LumistageError):
    """A pipeline module the studio needs is not in this build."""


def has_part(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def need(module: str, purpose: str) -> ModuleType:
    """Import a pipeline module, or raise a one-line error naming it and what it is for."""
    if not has_part(module):
        raise MissingPartError(f"{purpose} is not available in this build: {module} is missing")
    return importlib.import_module(module)


def need_attr(module: str, name: str, purpose: str):
    mod = need(module, purpose)
    if not hasattr(mod, name):
        raise MissingPartError(f"{purpose} is not available in this build: {module}.{name} is missing")
    return getattr(mod, name)


def find(name: str, modules: tuple[str, ...], purpose: str):
    """``name`` from the first of ``modules`` that has it (the interfaces name the package;
    a part may keep it in a submodule)."""
    for module in modules:
        if has_part(module):
            mod = importlib.import_module(module)
            if hasattr(mod, name):
                return getattr(mod, name)
    raise MissingPartError(f"{purpose} is not available in this build: {name} is not in "
                           f"{' or '.join(modules)}")
