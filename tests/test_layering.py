"""The import-linter contract that keeps measurement code out of the product covers every
product module: a new top-level module of pipeline/ must be added to its list."""

from __future__ import annotations

import pkgutil
import tomllib
from pathlib import Path

import pipeline

MEASUREMENT = {"pipeline.bench", "pipeline.experiments"}


def test_every_product_module_is_under_the_no_measurement_contract() -> None:
    doc = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text(encoding="utf-8"))
    contract = next(c for c in doc["tool"]["importlinter"]["contracts"]
                    if c["name"] == "product code never imports measurement code")
    assert set(contract["forbidden_modules"]) == MEASUREMENT
    top = {f"pipeline.{m.name}" for m in pkgutil.iter_modules(pipeline.__path__)}
    assert top >= MEASUREMENT
    missing = top - MEASUREMENT - set(contract["source_modules"])
    assert not missing, f"add {sorted(missing)} to the contract's source_modules in pyproject.toml"


def test_the_camera_interface_imports_no_backend() -> None:
    """camera.py is the interface the backends import; importing it loads neither backend
    (the lazy re-exports that made an import cycle are gone)."""
    import subprocess
    import sys

    code = ("import sys, pipeline.acquisition.camera as c; "
            "print(sorted(m for m in sys.modules if m.endswith(('opencv_camera', 'virtual_camera'))), "
            "hasattr(c, 'VirtualCamera'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[] False"
