"""Distributed reconstruction against the single-process run of the same job
(``lumistage bench reconstruct --workers 1,2``), and the library prediction from its figures.

One virtual session is captured; it is reconstructed in this process with all ``threads``,
then on a LocalCluster of N worker processes with ``threads // N`` torch threads each (the
same total cores), every run with warm kernels. Throughput is pixels / wall seconds of the
reconstruction (the cluster's start is reported apart: a batch pays it once). Per-chunk
costs and transfer sizes come from the runs themselves.
"""

from __future__ import annotations

import pickle
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.bench.reconstruct import capture_session
from pipeline.distributed import ClusterOptions, DaskRunner, open_cluster
from pipeline.fit.warmup import warm_up
from pipeline.reconstruct import ChunkTask, FitSpec, LocalRunner, reconstruct_session

# sample-region pixels of one 2,736 x 2,192 kang2018 photograph (docs/demo.md)
FULL_PHOTO_PIXELS = 3_544_472
FULL_PHOTO_SIZE = (2736, 2192)


class TimedLocalRunner(LocalRunner):
    """The single-process runner, timing each chunk and keeping the spec's size."""

    def __init__(self, device: str) -> None:
        super().__init__(device)
        self.chunk_seconds: list[float] = []
        self.spec_bytes = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.handling_seconds = 0.0  # the caller's time per returned chunk (saving it)

    def run(self, spec: FitSpec, tasks: Iterable[ChunkTask], cancel: Callable[[], bool] | None
            ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        # what a distributed run broadcasts once: the spec as pickled (its tensors included)
        self.spec_bytes = len(pickle.dumps(spec.to("cpu"), protocol=5))
        t = time.perf_counter()
        for index, arrays in super().run(spec, self._counted(tasks), cancel):
            self.chunk_seconds.append(time.perf_counter() - t)
            self.bytes_out += sum(int(a.nbytes) for a in arrays.values())
            back = time.perf_counter()
            yield index, arrays
            t = time.perf_counter()
            self.handling_seconds += t - back

    def _counted(self, tasks: Iterable[ChunkTask]) -> Iterator[ChunkTask]:
        for task in tasks:
            self.bytes_in += int(task[1].nbytes + task[2].nbytes + (0 if task[3] is None else task[3].nbytes))
            yield task


def peak_rss_bytes() -> int:
    """This process's peak resident memory (VmHWM; ru_maxrss where /proc is not there)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _max_difference(a: Path, b: Path) -> float:
    """The largest difference between two maps folders, relative to each map's range (0: identical)."""
    from pipeline.maps.svbrdf import load_maps

    ma, mb = load_maps(a), load_maps(b)
    worst = 0.0
    for k in ("normal", "tangent", "alpha_x", "alpha_y", "rho_d", "rho_s", "residual", "flags"):
        x, y = np.asarray(getattr(ma, k), np.float64), np.asarray(getattr(mb, k), np.float64)
        span = float(x.max() - x.min()) or 1.0
        worst = max(worst, float(np.abs(x - y).max()) / span)
    return worst


def client_costs(folder: Path, maps: Path) -> dict[str, float]:
    """The client's own work, timed part by part so that it scales to a full photograph:
    reading and gathering the photographs (per image pixel), writing the maps (per texel)."""
    from pipeline.acquisition.session import Session
    from pipeline.maps.svbrdf import load_maps, save_maps

    session = Session.open(folder)
    width, height = session.image_size()
    pick = np.arange(0, width * height, 2)
    t = time.perf_counter()
    for i in range(session.num_images):
        session.image(i).reshape(-1, 3)[pick]
    read = (time.perf_counter() - t) / (session.num_images * width * height)
    m = load_maps(maps)
    with tempfile.TemporaryDirectory(prefix="lumistage-bench-maps-") as tmp:
        t = time.perf_counter()
        save_maps(m, Path(tmp) / "maps")
        write = (time.perf_counter() - t) / (m.shape[0] * m.shape[1])
    return {"read_s_per_image_pixel": read, "write_s_per_texel": write, "images": session.num_images,
            "image_pixels": width * height, "texels": m.shape[0] * m.shape[1]}


def _single_run(folder: Path, out: Path, chunk: int, decode: str) -> tuple[float, TimedLocalRunner]:
    local = TimedLocalRunner("cpu")
    t = time.perf_counter()
    reconstruct_session(folder, out, chunk_pixels=chunk, decode=decode, runner=local, resume=False)
    return time.perf_counter() - t, local


def _cluster_run(cluster: Any, folder: Path, out: Path, chunk: int, decode: str) -> tuple[float, DaskRunner]:
    runner = DaskRunner(cluster)
    t = time.perf_counter()
    reconstruct_session(folder, out, chunk_pixels=chunk, decode=decode, runner=runner, resume=False)
    return time.perf_counter() - t, runner


def measure_distributed(model_name: str, sample: str, resolution: int, binning: int, chunk: int,
                        workers: list[int], threads: int, decode: str = "rgb", repeats: int = 1
                        ) -> dict[str, Any]:
    """The single-process row and one row per worker count, each with its ratio to the first.

    Every cluster is started first and kept up; then ``repeats`` rounds each run the single
    process and every cluster once, in turn, so that a change of the machine's load hits all
    of them alike; each row is its fastest round."""
    import contextlib

    torch.set_num_threads(threads)
    warm_up()
    with tempfile.TemporaryDirectory(prefix="lumistage-bench-dist-") as tmp, contextlib.ExitStack() as stack:
        folder = capture_session(Path(tmp) / "session", model_name, sample, resolution, binning)
        clusters, starts = [], []
        for n in workers:
            t = time.perf_counter()
            clusters.append(stack.enter_context(open_cluster(ClusterOptions(workers=n,
                                                                            threads=max(1, threads // n)))))
            starts.append(time.perf_counter() - t)
        ref = Path(tmp) / "single"
        best_single: tuple[float, TimedLocalRunner] | None = None
        best: list[tuple[float, DaskRunner] | None] = [None] * len(workers)
        for _ in range(max(1, repeats)):
            run = _single_run(folder, ref, chunk, decode)
            best_single = run if best_single is None or run[0] < best_single[0] else best_single
            for i, cluster in enumerate(clusters):
                got = _cluster_run(cluster, folder, Path(tmp) / f"workers-{workers[i]}", chunk, decode)
                cur = best[i]
                best[i] = got if cur is None or got[0] < cur[0] else cur
        peaks = [max(c.client.run(peak_rss_bytes).values()) for c in clusters]
        from pipeline.maps.svbrdf import load_maps

        pixels = int(load_maps(ref).metadata["pixels_fitted"])
        client = client_costs(folder, ref)
        assert best_single is not None
        single_s, local = best_single
        chunk_phase = sum(local.chunk_seconds)
        rows: list[dict[str, Any]] = [{
            "run": "single process", "workers": 0, "threads_per_worker": threads, "seconds": single_s,
            "pixels_per_s": pixels / single_s, "ratio": 1.0, "chunks": len(local.chunk_seconds),
            "chunk_seconds_mean": chunk_phase / max(1, len(local.chunk_seconds)),
            "client_seconds": single_s - chunk_phase}]
        for i, n in enumerate(workers):
            row = best[i]
            assert row is not None
            dt, runner = row
            st = runner.stats
            rows.append({
                "run": f"{n} workers x {max(1, threads // n)} threads", "workers": n,
                "threads_per_worker": max(1, threads // n), "seconds": dt, "pixels_per_s": pixels / dt,
                "ratio": (pixels / dt) / rows[0]["pixels_per_s"], "chunks": st.chunks,
                "chunk_seconds_mean": float(np.mean(st.worker_seconds)), "client_seconds": dt - st.seconds,
                "cluster_start_seconds": starts[i], "worker_peak_rss_bytes": peaks[i],
                # the share of the chunk phase the workers spent fitting (the rest: waiting for
                # chunks, transfers, scheduling, and the last round's idle workers)
                "workers_busy": sum(st.worker_seconds) / max(1e-9, n * st.seconds),
                "max_difference_of_range": _max_difference(Path(tmp) / f"workers-{n}", ref)})
    return {"model": model_name, "sample": sample, "resolution": resolution, "binning": binning,
            "chunk": chunk, "decode": decode, "pixels": pixels, "threads": threads, "repeats": repeats,
            "spec_bytes": local.spec_bytes, "chunk_bytes_in_per_pixel": local.bytes_in / pixels,
            "chunk_bytes_out_per_pixel": local.bytes_out / pixels, "rows": rows,
            "client": {**client, "chunk_save_s_per_pixel": local.handling_seconds / pixels}}


def predict_library(result: dict[str, Any], samples: int, pixels_per_sample: int, worker_counts: list[int],
                    network_bytes_per_s: float) -> list[dict[str, Any]]:
    """Hours for ``samples`` full photographs on W one-core workers, from the measured figures:
    per sample, the client's own work (reading the photographs, saving chunks, writing one texel
    a pixel; not overlapped with the fit) plus the larger of the fit spread over W workers and the
    chunk traffic through the client's network link."""
    pixels = result["pixels"]
    one_core = next((r for r in result["rows"] if r["workers"] and r["threads_per_worker"] == 1),
                    result["rows"][-1])
    core_s = one_core["chunk_seconds_mean"] * one_core["chunks"] * one_core["threads_per_worker"]
    fit_s_per_px = core_s / pixels  # core-seconds a pixel (exact for 1-thread workers)
    c = result["client"]
    w_img, h_img = FULL_PHOTO_SIZE
    client = (c["images"] * w_img * h_img * c["read_s_per_image_pixel"]
              + pixels_per_sample * (c["chunk_save_s_per_pixel"] + c["write_s_per_texel"]))
    bytes_per_px = result["chunk_bytes_in_per_pixel"] + result["chunk_bytes_out_per_pixel"]
    rows = []
    for w in worker_counts:
        fit = pixels_per_sample * fit_s_per_px / w
        net = pixels_per_sample * bytes_per_px / network_bytes_per_s
        per_sample = client + max(fit, net)
        limit = "fit" if fit >= max(net, client) else ("client" if client >= net else "network")
        rows.append({"workers": w, "hours": samples * per_sample / 3600, "fit_s": fit, "network_s": net,
                     "client_s": client, "limit": limit})
    return rows
