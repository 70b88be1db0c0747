"""The memory benchmark's synthetic session is a real, complete session that reconstructs."""

from __future__ import annotations


def test_memory_bench_reconstructs_its_chunks_in_a_fresh_process(tmp_path) -> None:
    from pipeline.acquisition.session import Session
    from pipeline.bench.memory import measure

    r = measure(tmp_path, "mini", num_patterns=16, size=24, chunks=1, chunk_pixels=64, log=lambda s: None)
    s = Session.open(tmp_path / "session")
    assert s.complete and not s.missing() and s.num_images == 16 and s.image_size() == (24, 24)
    assert r["pixels_fitted"] == 64 and r["pixels_to_fit"] > 64
    assert r["peak_rss_mib"] >= r["rss_mib_at_start"] > 50
    assert r["kernels_warm_up_s"] > 0  # run before the clock: compiling is not the throughput
    assert (tmp_path / "maps" / ".partial" / "chunk_00000.npz").exists()  # stopped after one chunk


def test_a_trained_models_session_renders_every_pixel_at_its_own_point(tmp_path) -> None:
    """--model: the shipped model's patterns; a pixel's measurements are its own material's."""
    import numpy as np

    from pipeline.acquisition.session import Session
    from pipeline.bench.memory import measure
    from pipeline.ldae.modelio import load_model

    r = measure(tmp_path, "mini", size=16, chunks=0, chunk_pixels=64, log=lambda s: None,
                model_name="mini-16")
    s = Session.open(tmp_path / "session")
    assert s.complete and s.num_images == 16 and r["model"] == "mini-16"
    assert np.array_equal(s.patterns(), load_model("mini-16").patterns_uint8())
    assert r["pixels_fitted"] == r["pixels_to_fit"] > 64  # chunks=0: the whole capture
    img = s.image(0).reshape(-1, 3)
    assert len(np.unique(img[:, 0])) > img.shape[0] // 2  # not drawn from a small pool
