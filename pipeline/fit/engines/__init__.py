"""The fitter's engines, one module each, behind :class:`FitEngine`; chosen once per fit.

* :class:`CompiledCpuEngine` (``compiled.py``): numba kernels, a compiled LM loop per
  point. Runs on the CPU whenever numba is importable and not switched off.
* :class:`BatchedTorchEngine` (``batched_torch.py``): torch tensors, all points of a
  chunk stepping together. Runs on CUDA, and on the CPU with ``LUMISTAGE_FIT_KERNELS=0``.

Both take the same steps (a test compares their fits). A third engine is one more
module with the two methods of :class:`FitEngine` and a line in :func:`select_engine`.
"""

from __future__ import annotations

import torch

from pipeline.fit import kernels
from pipeline.fit.engines.base import FitEngine
from pipeline.fit.engines.batched_torch import BatchedTorchEngine
from pipeline.fit.engines.compiled import CompiledCpuEngine

__all__ = ["BatchedTorchEngine", "CompiledCpuEngine", "FitEngine", "select_engine"]


def select_engine(device: str | torch.device) -> FitEngine:
    """The engine for fits on ``device``."""
    if torch.device(device).type == "cpu" and kernels.available():
        return CompiledCpuEngine()
    return BatchedTorchEngine()
