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
    assert (tmp_path / "maps" / ".partial" / "chunk_00000.npz").exists()  # stopped after one chunk
