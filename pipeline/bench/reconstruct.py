"""Reconstruction throughput (``lumistage bench reconstruct``): the decoder alone, the
model's whole decode call, and a small virtual session reconstructed end to end."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from pipeline.acquisition.samples import load_sample
from pipeline.demo import capture_virtual
from pipeline.ldae.modelio import load_model, rig_of_model
from pipeline.maps.svbrdf import load_maps
from pipeline.memory_budget import check_memory, held_out_estimate, stream_estimate
from pipeline.physics.synthesis import LumitexelStream
from pipeline.reconstruct import reconstruct_session


def best_time(fn: Callable[[], object], repeats: int, sync: Callable[[], None]) -> float:
    """Best-of-``repeats`` wall seconds of ``fn`` after one warm-up call."""
    fn()
    sync()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t)
    return best


def measure_decode(model_name: str, batch: int, repeats: int, device: str) -> dict[str, float | str | int]:
    """Best-of-``repeats`` seconds of LdaeModel.decode and of the decoder MLP alone, same batch."""
    model = load_model(model_name).to(device)
    rig = rig_of_model(model)
    check_memory(held_out_estimate(batch, rig.num_leds) + stream_estimate(batch, rig.num_leds),
                 f"bench reconstruct decoding {batch:,} lumitexels of {rig.name} at a time",
                 "use a smaller --batch")
    _, lum = LumitexelStream(rig, batch, seed=0, device=device).next_batch()
    meas = model.measure(lum)
    code = meas - model.patterns_quantized() @ model.net.mean
    model.net.eval()

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def bare() -> None:
        with torch.no_grad():
            model.net.decoder(code)

    t_decode = best_time(lambda: model.decode(meas), repeats, sync)
    t_bare = best_time(bare, repeats, sync)
    row: dict[str, float | str | int] = {
        "model": str(model.path.name), "rig": rig.name, "num_leds": rig.num_leds, "device": device,
        "batch": batch, "decode_lumitexels_per_s": batch / t_decode,
        "bare_decoder_lumitexels_per_s": batch / t_bare, "glue_fraction": 1.0 - t_bare / t_decode}
    if device == "cpu":
        row.update(measure_int8(model.net.decoder, code, repeats))
    return row


def measure_int8(decoder: torch.nn.Module, code: torch.Tensor, repeats: int) -> dict[str, float]:
    """torch's own int8 dynamic quantization of the decoder's linear layers (CPU): its bare
    forward rate and its largest error relative to the float decoder's output range."""
    import copy
    import warnings

    with warnings.catch_warnings():
        # torch.ao.quantization is deprecated (kept for this A/B only); its quantized-tensor
        # constructors warn too
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", UserWarning)
        from torch.ao.quantization import quantize_dynamic

        q = quantize_dynamic(copy.deepcopy(decoder).eval(), {torch.nn.Linear}, dtype=torch.qint8)
    with torch.no_grad():
        ref, out = decoder(code), q(code)
        t_q = best_time(lambda: q(code), repeats, lambda: None)
    span = float(ref.max() - ref.min()) or 1.0
    return {"int8_bare_decoder_lumitexels_per_s": code.shape[0] / t_q,
            "int8_max_error_of_range": float((out - ref).abs().max()) / span,
            "int8_mean_error_of_range": float((out - ref).abs().mean()) / span}


def capture_session(folder: Path, model_name: str, sample: str, resolution: int, binning: int) -> Path:
    """A virtual patterns session of ``sample`` under the model's patterns (the benches' input)."""
    rig = rig_of_model(load_model(model_name))
    for _ in capture_virtual(folder, rig, load_sample(sample, resolution), olat=False, model=model_name,
                             binning=binning, seed=0, cancel=None, stage="capture"):
        pass
    return folder


def measure_end_to_end(model_name: str, sample: str, resolution: int, binning: int, device: str,
                       decodes: tuple[str, ...] = ("rgb",)) -> list[dict[str, float | int | str]]:
    """Capture a small virtual session, then time reconstruct_session on it, once per decode mode."""
    with tempfile.TemporaryDirectory(prefix="lumistage-bench-") as tmp:
        folder = capture_session(Path(tmp) / "session", model_name, sample, resolution, binning)
        rows: list[dict[str, float | int | str]] = []
        for decode in decodes:
            t, cpu = time.perf_counter(), time.process_time()
            out = reconstruct_session(folder, Path(tmp) / f"maps-{decode}", device=device, decode=decode)
            dt, dcpu = time.perf_counter() - t, time.process_time() - cpu
            pixels = int(load_maps(out).metadata["pixels_fitted"])
            rows.append({"decode": decode, "pixels": pixels, "seconds": dt, "pixels_per_s": pixels / dt,
                         "cpu_seconds": dcpu, "pixels_per_cpu_s": pixels / max(dcpu, 1e-9)})
    return rows


def measure_stages(model_name: str, sample: str, resolution: int, binning: int, chunk: int, repeats: int,
                   device: str, decode: str = "rgb") -> dict[str, Any]:
    """Wall seconds of each stage of one reconstruction chunk (the session's first ``chunk``
    pixels), best of ``repeats`` after a warm-up run: decode, the chunk's geometry, the fit of
    the decoded lumitexels, the refinement against the photographs, the confidence."""
    import numpy as np

    from pipeline.acquisition.session import Session
    from pipeline.fit.warmup import warm_up
    from pipeline.reconstruct import _fit_chunk, _gather_measurements, _Plan

    warm_up()
    with tempfile.TemporaryDirectory(prefix="lumistage-bench-") as tmp:
        folder = capture_session(Path(tmp) / "session", model_name, sample, resolution, binning)
        plan = _Plan(Session.open(folder), None, device, decode=decode, chunk_pixels=chunk)
        meas = None
        for _, arr in _gather_measurements(plan, Path(tmp), None):
            meas = arr if arr is not None else meas
        assert meas is not None
        n = min(chunk, int(plan.pixels.size))
        spec = plan.spec().to(device)
        weights = None if plan.weights is None else plan.weights[:n]
        best: dict[str, float] | None = None
        for _ in range(max(1, repeats) + 1):  # the first is the warm-up
            stages: dict[str, float] = {}
            chunk_meas = np.ascontiguousarray(meas[:n])
            _fit_chunk(spec, chunk_meas, plan.positions[:n], device, None, weights, stages)
            if best is None or sum(stages.values()) < sum(best.values()):
                best = stages
    assert best is not None
    return {"model": model_name, "sample": sample, "pixels": n, "decode": decode, "device": device,
            "threads": torch.get_num_threads(), "stage_seconds": best, "seconds": sum(best.values()),
            "pixels_per_s": n / sum(best.values())}
