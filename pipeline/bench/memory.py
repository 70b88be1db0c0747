"""Peak memory of reconstruction on a large capture (issue: 512 x 512 on kang2018 within ~4 GB).

Builds what such a run needs without the hours a real one takes: an untrained model of the
rig's full architecture (memory does not depend on the weights' values), a complete
patterns session of ``size`` x ``size`` HDR images of plausible measurements (each pixel
the encoded lumitexel of a random Sec. 5.2 material, so the fitter does its real work),
then runs ``reconstruct_steps`` for the first ``chunks`` chunks and reads the process's
peak resident set size. Reconstruction holds one chunk at a time (docs/reconstruction.md),
so its peak is reached in the first chunks; the run then stops, as a user cancelling would.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB.

    Linux's VmHWM belongs to the process image, so a freshly started process reads its own
    peak (``ru_maxrss`` would carry over the parent's across exec); elsewhere ``ru_maxrss``.
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_session(folder: Path, rig_name: str, num_patterns: int, size: int, seed: int = 0,
                 widths: str | None = None, model_name: str | None = None) -> Path:
    """An untrained model (the rig's default decoder, or ``widths``: a preset or 10 widths)
    and a complete size x size patterns session for it, under ``folder``. ``model_name``: a
    trained model's patterns instead, every pixel a random material rendered at its own plane
    point (what a reconstruction's timing needs: the decoder and the fit see real data)."""
    from pipeline.acquisition.geometry import PinholeCamera
    from pipeline.acquisition.session import Session
    from pipeline.ldae.model import LdaeArchitecture, LdaeNet, parse_widths
    from pipeline.ldae.modelio import load_model, save_model
    from pipeline.physics.lumitexel import RigTensors
    from pipeline.physics.rig import load_rig
    from pipeline.physics.synthesis import sample_parameters

    rig = load_rig(rig_name)
    torch.manual_seed(seed)
    camera = PinholeCamera.from_rig(rig.camera).resized(size, size)
    gen = torch.Generator().manual_seed(seed)
    if model_name is not None:
        model = load_model(model_name, rig)
        model_dir = model.path
        num_patterns = int(model.patterns_quantized().shape[0])
        params = sample_parameters(size * size, rig.sample_region, gen)
        hits, _ = camera.intersect_plane(np.zeros(3), np.array([0.0, 0.0, 1.0]))
        params.position = torch.as_tensor(np.nan_to_num(hits.reshape(-1, 3)), dtype=torch.float32)
        params.position[:, 2] = 0.0
        pool = _render_measurements(params, RigTensors.from_rig(rig), model.patterns_quantized())
        pick = np.arange(size * size)
    else:
        net = LdaeNet(LdaeArchitecture(rig.num_leds, num_patterns, parse_widths(widths) if widths else ()))
        model_dir = save_model(folder / "model", net, rig, training={"untrained": "memory benchmark"},
                               step=0, metrics={})
        model = load_model(model_dir, rig)
        # measurements of a pool of random materials; pixels draw from the pool
        params = sample_parameters(4096, rig.sample_region, gen)
        with torch.no_grad():
            pool = (params.render(RigTensors.from_rig(rig)) @ model.patterns_quantized().t()).numpy()
        pick = np.random.default_rng(seed).integers(0, len(pool), size * size)
    session = Session.create(folder / "session", rig=rig, kind="patterns",
                             camera={"backend": "synthetic", "purpose": "memory benchmark", "width": size,
                                     "height": size},
                             camera_model=camera, patterns=model.patterns_uint8(),
                             model={"name": model_name or "untrained", "path": str(model_dir),
                                    "sha256": model.sha256, "num_patterns": num_patterns})
    tint = np.array([1.0, 0.9, 0.8], np.float32)
    for k in range(num_patterns):
        img = (pool[pick, k].reshape(size, size, 1) * tint).astype(np.float32)
        session.record_image(k, img, np.zeros((size, size, 3), np.uint8), [1.0], 1.0, 0, 0)
    session.mark_complete()
    return folder / "session"


def _render_measurements(params: Any, rig_t: Any, patterns: torch.Tensor, step: int = 1024) -> np.ndarray:
    """The patterns' measurements (N, #) of each point's lumitexel, rendered ``step`` points at a time."""
    from dataclasses import fields

    out = np.empty((len(params), patterns.shape[0]), np.float32)
    with torch.no_grad():
        for a in range(0, len(params), step):
            part = type(params)(**{f.name: getattr(params, f.name)[a:a + step] for f in fields(params)})
            out[a:a + step] = (part.render(rig_t) @ patterns.t()).numpy()
    return out


def _reconstruct_peak(session: str, out: str, chunks: int, chunk_pixels: int, size: int, device: str,
                      threads: int) -> dict[str, Any]:
    """In a fresh process: reconstruct the first ``chunks`` chunks; peak RSS and timing."""
    from pipeline.fit.warmup import warm_up
    from pipeline.reconstruct import reconstruct_steps

    if threads:
        torch.set_num_threads(threads)
    # the fitting kernels compiled (or loaded) before the clock starts: a machine compiles them
    # once (make setup does), and ~40 s of compiling is not the reconstruction's throughput
    warm_up_s = warm_up()
    start = peak_rss_mib()
    fitted, total, t0 = 0, 0, time.perf_counter()
    for ev in reconstruct_steps(session, out, device=device, chunk_pixels=chunk_pixels, resolution=size):
        total = ev.total
        if ev.stage == "fit":
            fitted = ev.done
            if chunks and fitted >= chunks * chunk_pixels:  # 0: the whole capture
                break
    seconds = time.perf_counter() - t0
    return {"pixels_to_fit": total, "pixels_fitted": fitted, "peak_rss_mib": round(peak_rss_mib(), 1),
            "rss_mib_at_start": round(start, 1), "kernels_warm_up_s": round(warm_up_s, 1),
            "seconds_reconstructing": round(seconds, 1),
            "pixels_per_s": fitted / max(seconds, 1e-9)}


def measure(folder: str | Path, rig_name: str = "kang2018", num_patterns: int = 32, size: int = 512,
            chunks: int = 2, chunk_pixels: int = 2048, device: str = "cpu",
            log: Callable[[str], None] = print, widths: str | None = None,
            model_name: str | None = None) -> dict[str, Any]:
    """Make the session here, reconstruct in a fresh process (so its peak is its own);
    ``chunks`` 0: the whole capture."""
    import multiprocessing

    folder = Path(folder)
    t0 = time.perf_counter()
    session = make_session(folder, rig_name, num_patterns, size, widths=widths, model_name=model_name)
    log(f"session of {size}x{size} px, {num_patterns} patterns on {rig_name} written in "
        f"{time.perf_counter() - t0:.0f} s; reconstructing {chunks} chunks of {chunk_pixels} pixels")
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        r = pool.apply(_reconstruct_peak, (str(session), str(folder / "maps"), chunks, chunk_pixels, size,
                                           device, torch.get_num_threads()))
    return {"rig": rig_name, "num_patterns": num_patterns, "size": size, "chunk_pixels": chunk_pixels,
            "device": device, "widths": widths or "default", "model": model_name or "untrained", **r}
