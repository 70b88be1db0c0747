"""``lumistage experiment decode-modes``: one decode per pixel (luminance) against three (RGB).

Reconstructs the patterns session of finished demo folders (``lumistage demo --out DIR``)
with each decode mode, with and without the refinement, times each run and scores the
maps under the demo's novel lights and view against the ground truth exactly as the demo
does. The table in docs/reconstruction.md comes from this. Slow; never part of the tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import LumistageError
from pipeline.experiments.refine_noise import score_maps

Log = Callable[[str], None]


def compare_decode_modes(demo_dirs: Sequence[str | Path], out: str | Path,
                         modes: Sequence[str] = ("rgb", "luminance"), device: str = "cpu",
                         log: Log = print) -> dict[str, dict[str, dict[str, Any]]]:
    """{sample: {"<mode>" or "<mode> no-refine": {psnr_db, ssim, seconds}}}."""
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    table: dict[str, dict[str, dict[str, Any]]] = {}
    for folder in map(Path, demo_dirs):
        if not (folder / "session" / "manifest.json").exists() or not (folder / "olat-maps").exists():
            raise LumistageError(f"{folder}: not a finished demo folder (run lumistage demo --out {folder})")
        sample = folder.name
        table[sample] = {}
        for refine in (True, False):
            for mode in modes:
                key = mode if refine else f"{mode} no-refine"
                maps_dir = Path(out) / sample / key.replace(" ", "-")
                t = time.perf_counter()
                reconstruct_session(folder / "session", maps_dir, device=device, resume=False,
                                    refine=refine, decode=mode)
                seconds = time.perf_counter() - t
                psnr, ssim = score_maps(folder, load_maps(maps_dir), device)
                table[sample][key] = {"psnr_db": psnr, "ssim": ssim, "seconds": seconds}
                log(f"{sample:16s} {key:>20s}: PSNR {psnr:6.2f} dB  SSIM {ssim:.4f}  {seconds:6.1f} s")
    return table
