"""Fit a reconstruction's chunks on a Dask cluster (a ``ChunkRunner`` of pipeline.reconstruct).

The fit spec (model, fit rig, calibration: the same for every chunk) goes to every worker
once, as a Dask worker plugin: the scheduler keeps the plugin and sets it up on each worker,
a worker that joins or is restarted later included (a scattered copy would be lost with
the worker holding it). Each chunk task carries only its own measurements and positions,
and returns only its fit arrays. The chunk data travel inside the task, so the
scheduler keeps them until the task is done: a worker that dies takes nothing with it, and
Dask simply runs its chunks again on another worker. At most a few chunks per worker thread
are in flight, so the client never holds much more than that beyond the measurements.
"""

from __future__ import annotations

import contextlib
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from distributed import WorkerPlugin

from pipeline.errors import CancelledError, ClusterError, LumistageError
from pipeline.reconstruct import ChunkTask, FitSpec, fit_chunk

IN_FLIGHT_PER_THREAD = 2  # queued chunks per worker thread: one running, one on its way
POLL_S = 0.25  # how often a wait for chunks looks at the cancel token


def worker_info(warm: bool = True) -> dict[str, Any]:
    """What a worker (or the client) runs, compared before any work is sent; ``warm``: load the
    fitter's compiled kernels first (seconds per new process), so no chunk pays for it."""
    import importlib.metadata

    import torch

    warm_seconds = 0.0
    if warm:
        from pipeline.fit.warmup import warm_up

        warm_seconds = warm_up()

    try:
        version = importlib.metadata.version("lumistage")
    except importlib.metadata.PackageNotFoundError:
        version = "source"
    return {"lumistage": version, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "warm_up_s": round(warm_seconds, 3)}


# the specs a worker process holds, by run id, each on the device its chunks run on
_SPECS: dict[str, FitSpec] = {}


class SpecPlugin(WorkerPlugin):
    """The worker plugin that holds one run's fit spec on every worker."""

    def __init__(self, run_id: str, spec: FitSpec, device: str) -> None:
        self.name = f"lumistage-spec-{run_id}"
        self.run_id, self.spec, self.device = run_id, spec, device

    def setup(self, worker: Any = None) -> None:
        from pipeline.allocator import keep_freed_memory
        from pipeline.reconstruct import resolve_device

        # as the lumistage command does for itself: a worker process (a Dask nanny even sets
        # MALLOC_TRIM_THRESHOLD_=64 KiB) otherwise page-faults every large temporary afresh,
        # which made each chunk 1.5-1.7x slower there than in a single process (docs/distributed.md)
        keep_freed_memory()
        _SPECS[self.run_id] = self.spec.to(resolve_device(self.device))

    def teardown(self, worker: Any = None) -> None:
        _SPECS.pop(self.run_id, None)


def fit_on_worker(run_id: str, meas: np.ndarray, positions: np.ndarray, device: str, threads: int,
                  weights: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], float]:
    """A worker's task: one chunk's fit arrays and the seconds its fit took there."""
    import torch

    from pipeline.reconstruct import resolve_device

    if threads and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    spec = _SPECS.get(run_id)
    if spec is None:
        raise ClusterError(f"this worker has not received the fit spec of run {run_id}")
    t = time.perf_counter()
    arrays = fit_chunk(spec, meas, positions, resolve_device(device), None, weights)
    return arrays, time.perf_counter() - t


@dataclass
class RunStats:
    """What a run sent and got back, for the benchmark and the docs' model of the work."""

    chunks: int = 0
    worker_seconds: list[float] = field(default_factory=list)
    bytes_in: int = 0  # chunk measurements and positions sent
    bytes_out: int = 0  # fit arrays returned
    seconds: float = 0.0  # wall time of the run's chunk phase


class DaskRunner:
    """Runs chunks on ``cluster`` (pipeline.distributed.cluster.Cluster); ``device``: each
    worker's torch device ("auto": CUDA where that worker has it)."""

    def __init__(self, cluster: Any, device: str = "cpu") -> None:
        self.cluster = cluster
        self.worker_device = device
        self.device = f"dask ({cluster.description}; {device})"
        self.stats = RunStats()

    def run(self, spec: FitSpec, tasks: Iterable[ChunkTask], cancel: Callable[[], bool] | None
            ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        from distributed import wait

        client = self.cluster.client
        t0 = time.perf_counter()
        run_id = uuid.uuid4().hex[:10]
        plugin = SpecPlugin(run_id, spec.to("cpu"), self.worker_device)
        client.register_plugin(plugin, name=plugin.name)
        capacity = max(1, sum(client.nthreads().values())) * IN_FLIGHT_PER_THREAD
        todo = iter(tasks)
        pending: dict[Any, int] = {}
        exhausted = False
        try:
            while True:
                while not exhausted and len(pending) < capacity:
                    task = next(todo, None)
                    if task is None:
                        exhausted = True
                        break
                    index, meas, positions, weights = task
                    future = client.submit(fit_on_worker, run_id, meas, positions, self.worker_device,
                                           int(self.cluster.threads), weights,
                                           key=f"lumistage-chunk-{run_id}-{index}", pure=False)
                    pending[future] = index
                    self.stats.bytes_in += int(meas.nbytes + positions.nbytes
                                               + (0 if weights is None else weights.nbytes))
                if not pending:
                    break
                try:
                    finished = wait(list(pending), timeout=POLL_S, return_when="FIRST_COMPLETED").done
                except TimeoutError:
                    finished = set()
                if cancel is not None and cancel():
                    raise CancelledError("reconstruction cancelled")
                for future in finished:
                    index = pending.pop(future)
                    arrays, seconds = self._result(future, index)
                    self.stats.chunks += 1
                    self.stats.worker_seconds.append(seconds)
                    self.stats.bytes_out += sum(int(a.nbytes) for a in arrays.values())
                    yield index, arrays
        finally:
            if pending:
                client.cancel(list(pending))
            with contextlib.suppress(Exception):  # a lost scheduler: nothing left to tidy
                client.unregister_worker_plugin(plugin.name)
            self.stats.seconds += time.perf_counter() - t0

    def _result(self, future: Any, index: int) -> tuple[dict[str, np.ndarray], float]:
        """A chunk's result; a LumistageError from the fit passes through as it is, a failure of
        the cluster becomes a ClusterError naming the chunk."""
        try:
            return future.result()  # type: ignore[no-any-return]
        except LumistageError:
            raise
        except Exception as exc:
            raise ClusterError(f"chunk {index} failed on the cluster ({type(exc).__name__}: {exc}); the "
                               "chunks already fitted are saved, run the same command again to resume"
                               ) from exc
