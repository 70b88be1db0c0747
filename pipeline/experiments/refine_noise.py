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
    scores = score_maps_in_full(demo_dir, maps, device)
    return scores["psnr_db"], scores["ssim"]


def score_maps_in_full(demo_dir: Path, maps: Any, device: str = "cpu") -> dict[str, float]:
    """As the demo scores ``maps``: mean PSNR (dB) and SSIM of the novel renders, the worst
    render's PSNR and the sorted roughness pair's median relative error (all texels, and those
    with a visible lobe: pipeline.demo.parameter_errors)."""
    from pipeline.demo import NOVEL_RENDERS, _common_mask, parameter_errors
    from pipeline.maps.metrics import compare_renders
    from pipeline.maps.render import render_maps
    from pipeline.maps.svbrdf import load_maps

    gt = load_maps(demo_dir / "session" / "ground_truth")
    mask = _common_mask(maps, load_maps(demo_dir / "olat-maps"))
    scores = [compare_renders(render_maps(replace(gt, mask=mask), r.light, r.view, device),
                              render_maps(replace(maps, mask=mask), r.light, r.view, device))
              for r in NOVEL_RENDERS]
    errors = parameter_errors(gt, maps, mask)
    return {"psnr_db": float(np.mean([s["psnr_db"] for s in scores])),
            "ssim": float(np.mean([s["ssim"] for s in scores])),
            "worst_psnr_db": float(min(s["psnr_db"] for s in scores)),
            "roughness_rel_error_median": errors["roughness_rel_error_median"],
            "roughness_rel_error_median_visible_lobe": errors["roughness_rel_error_median_visible_lobe"]}


def sweep(demo_dirs: Sequence[str | Path], noises: Sequence[float], out: str | Path, device: str = "cpu",
          log: Log = print) -> dict[str, dict[str, dict[str, float]]]:
    """{sample: {setting: score_maps_in_full}}; setting is "no-refine" or the noise level."""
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
            scores = score_maps_in_full(folder, load_maps(maps_dir), device)
            table[sample][key] = scores
            lobe = scores["roughness_rel_error_median_visible_lobe"]
            log(f"{sample:16s} {key:>10s}: PSNR {scores['psnr_db']:6.2f} dB  SSIM {scores['ssim']:.4f}  "
                f"worst {scores['worst_psnr_db']:6.2f} dB  roughness error "
                f"{100 * scores['roughness_rel_error_median']:5.1f} % (visible lobe "
                + ("-" if lobe is None else f"{100 * lobe:.1f} %") + ")")
    return table
