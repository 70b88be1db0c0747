"""``lumistage experiment refine-noise``: the measurement-space refinement's stop level, swept.

Reconstructs the patterns session of finished demo folders (``lumistage demo --out DIR``)
again with each ``--noise`` setting (and without refinement), renders the maps under the
demo's novel lights and view and scores them against the ground truth exactly as the demo
does. The table in docs/reconstruction.md comes from this. Slow; never part of the tests.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import LumistageError

Log = Callable[[str], None]


def score_maps(demo_dir: Path, maps: Any, device: str = "cpu") -> tuple[float, float]:
    """Mean PSNR (dB) and SSIM of ``maps`` over the demo's novel renders, on the demo's mask."""
    from pipeline.demo import NOVEL_RENDERS, _common_mask
    from pipeline.maps.metrics import compare_renders
    from pipeline.maps.render import render_maps
    from pipeline.maps.svbrdf import load_maps

    gt = load_maps(demo_dir / "session" / "ground_truth")
    mask = _common_mask(maps, load_maps(demo_dir / "olat-maps"))
    scores = [compare_renders(render_maps(replace(gt, mask=mask), r.light, r.view, device),
                              render_maps(replace(maps, mask=mask), r.light, r.view, device))
              for r in NOVEL_RENDERS]
    return float(np.mean([s["psnr_db"] for s in scores])), float(np.mean([s["ssim"] for s in scores]))


def sweep(demo_dirs: Sequence[str | Path], noises: Sequence[float], out: str | Path, device: str = "cpu",
          log: Log = print) -> dict[str, dict[str, dict[str, float]]]:
    """{sample: {setting: {psnr_db, ssim}}}; setting is "no-refine" or the noise level."""
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    settings: list[float | None] = [None, *noises]
    table: dict[str, dict[str, dict[str, float]]] = {}
    for folder in map(Path, demo_dirs):
        if not (folder / "session" / "manifest.json").exists() or not (folder / "olat-maps").exists():
            raise LumistageError(f"{folder}: not a finished demo folder (run lumistage demo --out {folder})")
        sample = folder.name
        table[sample] = {}
        for noise in settings:
            key = "no-refine" if noise is None else f"{noise:g}"
            maps_dir = Path(out) / sample / key
            reconstruct_session(folder / "session", maps_dir, device=device, resume=True,
                                refine=noise is not None, noise=0.0 if noise is None else noise)
            psnr, ssim = score_maps(folder, load_maps(maps_dir), device)
            table[sample][key] = {"psnr_db": psnr, "ssim": ssim}
            log(f"{sample:16s} {key:>10s}: PSNR {psnr:6.2f} dB  SSIM {ssim:.4f}")
    return table
