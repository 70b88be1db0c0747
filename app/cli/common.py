"""Helpers shared by the subcommands: discovery of command modules, JSON output, paths."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from pipeline.errors import LumistageError

Handler = Callable[[argparse.Namespace], int | None]


def discover(package: ModuleType, prefix: str) -> list[ModuleType]:
    """Modules ``<package>.<prefix>*`` in name order (each has ``register(subparsers)``)."""
    names = sorted(m.name for m in pkgutil.iter_modules(package.__path__) if m.name.startswith(prefix))
    return [importlib.import_module(f"{package.__name__}.{name}") for name in names]


def print_json(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2, default=_json_default)
    sys.stdout.write("\n")


def _json_default(obj: Any) -> Any:
    try:
        import numpy as np

        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.generic):
            return obj.item()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def output_path(text: str, suffixes: tuple[str, ...] = ()) -> Path:
    """An output file path whose folder exists (created) and whose suffix is allowed."""
    path = Path(text)
    if suffixes and path.suffix.lower() not in suffixes:
        raise LumistageError(f"{path}: output must end in {' or '.join(suffixes)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def valid_torch_devices() -> list[str]:
    """The ``--device-torch`` values this machine can run: auto, cpu and each CUDA device."""
    import torch

    names = ["auto", "cpu"]
    if torch.cuda.is_available():
        names += ["cuda", *(f"cuda:{i}" for i in range(torch.cuda.device_count()))]
    return names


def torch_device(name: str) -> str:
    """'auto' gives CUDA when present, else the CPU; an explicit name is checked."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    valid = ", ".join(valid_torch_devices())
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise LumistageError(f"--device-torch {name!r} is not a device (valid here: {valid})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise LumistageError(f"CUDA was asked for but no CUDA device is available (valid here: {valid})")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise LumistageError(f"--device-torch {name!r}: this machine has {torch.cuda.device_count()} "
                             f"CUDA device(s) (valid here: {valid})")
    if device.type not in ("cpu", "cuda"):  # meta, mps, xla ...: Lumistage computes on CPU or CUDA
        raise LumistageError(f"--device-torch {name!r}: Lumistage runs on the CPU or CUDA "
                             f"(valid here: {valid})")
    return name


def add_device_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device-torch", dest="torch_device", default="auto",
                        help="torch device: auto (CUDA when present), cpu, cuda, cuda:1 ...")
