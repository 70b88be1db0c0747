"""Batch reconstruction: many sessions into ``OUT_ROOT/<session name>/``, one after the other
on the same runner (a Dask cluster, or this process), with one stream of progress events.

A session that fails (a corrupt manifest, a missing image, a wrong model) is recorded with its
error and the batch goes on; a cancel stops it. Each session's folder is an ordinary maps
folder written by pipeline.reconstruct (chunks under ``.partial/``, swapped in whole), so an
interrupted batch resumes, and a rerun skips the sessions whose maps are already complete
for the same inputs and options. The outcome goes to ``OUT_ROOT/batch-report.json``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import CancelledError, LumistageError
from pipeline.fileio import atomic_write_json, load_json_object
from pipeline.reconstruct import (
    DEFAULT_CHUNK_PIXELS,
    DEFAULT_DECODE,
    ChunkRunner,
    reconstruct_steps,
    refinement_record,
)

REPORT_NAME = "batch-report.json"
REPORT_FORMAT = "lumistage-batch-report"
REPORT_VERSION = 1
STATUSES = ("done", "skipped", "failed", "not run")


@dataclass(frozen=True)
class BatchOptions:
    """The reconstruction options every session of the batch gets (as ``lumistage reconstruct``)."""

    device: str = "cpu"
    chunk_pixels: int = DEFAULT_CHUNK_PIXELS
    resolution: int | None = None
    refine: bool = True
    noise: float = 0.01
    decode: str = DEFAULT_DECODE
    isotropic_test: bool = True  # as reconstruct (False: --always-anisotropic)
    restart: bool = False  # redo complete sessions too, and discard partial chunks


@dataclass
class SessionOutcome:
    session: str
    out: str
    status: str = "not run"  # one of STATUSES
    error: str | None = None
    pixels: int | None = None
    seconds: float = 0.0


@dataclass(frozen=True)
class BatchEvent:
    """Progress of session ``index`` (0-based) of ``count``: ``done`` of ``total`` pixels in
    ``stage`` (pipeline.reconstruct's stages, or skipped | failed | summary); ``overall`` is the
    batch's fraction done, ``eta_s`` the estimated seconds left (None until measurable)."""

    index: int
    count: int
    name: str
    done: int
    total: int
    stage: str
    message: str
    overall: float
    eta_s: float | None
    outcomes: tuple[SessionOutcome, ...] = field(default=(), compare=False)


def output_folders(sessions: Sequence[str | Path], out_root: Path) -> list[Path]:
    """``OUT_ROOT/<session folder name>`` for each session; two sessions of one name are refused."""
    names: dict[str, Path] = {}
    outs = []
    for s in sessions:
        folder = Path(s).resolve()
        if folder.name in names and names[folder.name] != folder:
            raise LumistageError(f"sessions {names[folder.name]} and {folder} have the same name "
                                 f"{folder.name!r}: their maps would share {out_root / folder.name}; "
                                 "rename one or run them in two batches")
        if folder.name in names:
            raise LumistageError(f"session {folder} is given twice")
        names[folder.name] = folder
        outs.append(out_root / folder.name)
    return outs


def is_complete(session: Path, out: Path, opts: BatchOptions) -> bool:
    """Whether ``out`` holds finished maps of ``session`` made with the same model and options
    (a resolution given now that was not recorded then redoes it)."""
    if not (out / "maps.json").is_file() or (out / ".partial").exists():
        return False
    try:
        meta = load_json_object(out / "maps.json").get("metadata") or {}
        manifest = load_json_object(session / "manifest.json")
    except LumistageError:
        return False
    if meta.get("session") != str(session.resolve()) or opts.resolution is not None:
        return False
    if meta.get("model") is None:  # OLAT: no model, no decode or refinement options
        return manifest.get("kind") == "olat"
    sha = (manifest.get("model") or {}).get("sha256")
    refinement = refinement_record(opts.noise, opts.isotropic_test) if opts.refine else None
    return ((sha is None or meta["model"].get("sha256") == sha) and meta.get("decode") == opts.decode
            and meta.get("refinement") == refinement)


def write_report(out_root: Path, outcomes: Sequence[SessionOutcome], started: float, opts: BatchOptions,
                 runner: str) -> Path:
    counts = {s: sum(o.status == s for o in outcomes) for s in STATUSES}
    doc: dict[str, Any] = {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "seconds": round(time.time() - started, 3), "runner": runner, "options": asdict(opts),
        "counts": counts, "sessions": [asdict(o) for o in outcomes]}
    path = out_root / REPORT_NAME
    atomic_write_json(path, doc)
    return path


def batch_reconstruct_steps(sessions: Sequence[str | Path], out_root: str | Path,
                            opts: BatchOptions | None = None, runner: ChunkRunner | None = None,
                            ) -> Iterator[BatchEvent]:
    """Reconstruct each session into ``out_root``; events as the sessions progress, the last one
    (stage "summary") carrying every outcome. The report is written even when cancelled."""
    opts = opts or BatchOptions()
    if not sessions:
        raise LumistageError("no sessions given")
    root = Path(out_root)
    if root.exists() and not root.is_dir():
        raise LumistageError(f"{root}: exists and is not a folder; give --out-root a folder")
    root.mkdir(parents=True, exist_ok=True)
    outs = output_folders(sessions, root)
    folders = [Path(s) for s in sessions]
    outcomes = [SessionOutcome(str(f), str(o)) for f, o in zip(folders, outs, strict=True)]
    skip = [not opts.restart and is_complete(f, o, opts) for f, o in zip(folders, outs, strict=True)]
    to_run = max(1, len(folders) - sum(skip))
    started, t0 = time.time(), time.perf_counter()
    finished = 0  # sessions run (done or failed), for the overall fraction
    count = len(folders)
    runner_name = "this process" if runner is None else str(runner.device)

    def event(i: int, done: int, total: int, stage: str, message: str) -> BatchEvent:
        part = done / total if total else 0.0
        overall = min(1.0, (finished + (part if stage not in ("failed", "skipped") else 0.0)) / to_run)
        elapsed = time.perf_counter() - t0
        eta = elapsed * (1.0 - overall) / overall if overall > 0.01 else None
        return BatchEvent(i, count, folders[i].name, done, total, stage, message, overall, eta)

    try:
        for i, (folder, out) in enumerate(zip(folders, outs, strict=True)):
            o = outcomes[i]
            if skip[i]:
                o.status = "skipped"
                yield event(i, 0, 0, "skipped", f"{out} is complete (--restart redoes it)")
                continue
            ts = time.perf_counter()
            try:
                last_total = 0
                for ev in reconstruct_steps(folder, out, device=opts.device, chunk_pixels=opts.chunk_pixels,
                                            resume=not opts.restart, resolution=opts.resolution,
                                            refine=opts.refine, noise=opts.noise, decode=opts.decode,
                                            isotropic_test=opts.isotropic_test,
                                            runner=runner):
                    last_total = ev.total
                    yield event(i, ev.done, ev.total, ev.stage, ev.message)
                o.status, o.pixels = "done", last_total
            except CancelledError:
                raise
            except Exception as exc:  # a bad session, a full disk, a bug: named, and the batch goes on
                o.status = "failed"
                known = isinstance(exc, LumistageError | OSError)
                o.error = str(exc) if known else f"{type(exc).__name__}: {exc}"
                yield event(i, 0, 0, "failed", o.error)
            finally:
                o.seconds = round(time.perf_counter() - ts, 3)
            finished += 1
    finally:
        report = write_report(root, outcomes, started, opts, runner_name)
    yield BatchEvent(count - 1, count, "", finished, to_run, "summary", f"report {report}", 1.0, 0.0,
                     tuple(outcomes))
