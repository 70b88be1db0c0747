"""Batch validation: each session of a batch scored against its own validation photographs.

``batch validate SESSION... --out-root DIR`` takes the maps ``batch reconstruct`` wrote for each
session (``DIR/<session name>``) and runs pipeline.validation on it, writing the session's
validation.json and validation.png into that maps folder, so a library can be ranked by how
well each reconstruction predicts photographs it was not fitted to. A session that fails (no
validation photographs, no maps, a corrupt image) is named and the others go on; the outcome
goes to ``DIR/batch-validate-report.json``, written also when cancelled.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pipeline.batch import output_folders
from pipeline.errors import CancelledError, LumistageError
from pipeline.fileio import atomic_write_json

REPORT_NAME = "batch-validate-report.json"
REPORT_FORMAT = "lumistage-batch-validate-report"
REPORT_VERSION = 1


@dataclass
class ValidationOutcome:
    session: str
    maps: str
    status: str = "not run"  # done | failed | not run
    error: str | None = None
    photographs: int | None = None
    psnr_db_mean: float | None = None
    psnr_db_min: float | None = None
    ssim_mean: float | None = None
    seconds: float = 0.0


def _validated(outcome: ValidationOutcome, report: dict[str, Any]) -> None:
    overall = report["overall"]
    outcome.status = "done"
    outcome.photographs = overall.get("photographs")
    outcome.psnr_db_mean = overall.get("psnr_db_mean")
    outcome.psnr_db_min = overall.get("psnr_db_min")
    outcome.ssim_mean = overall.get("ssim_mean")


def batch_validate_steps(sessions: Sequence[str | Path], out_root: str | Path, device: str = "cpu",
                         cancel: Callable[[], bool] | None = None,
                         ) -> Iterator[tuple[int, ValidationOutcome, list[ValidationOutcome]]]:
    """Validate each session's maps under ``out_root``; yields (index, its outcome, all outcomes)
    after each session. The report is written at the end, also when cancelled."""
    from pipeline.validation.report import validate_session

    if not sessions:
        raise LumistageError("no sessions given")
    root = Path(out_root)
    if not root.is_dir():
        raise LumistageError(f"{root}: no such folder; give --out-root the folder batch reconstruct wrote")
    folders = [Path(s) for s in sessions]
    outs = output_folders(folders, root)
    outcomes = [ValidationOutcome(str(f), str(o)) for f, o in zip(folders, outs, strict=True)]
    started = time.time()
    try:
        for i, (folder, maps) in enumerate(zip(folders, outs, strict=True)):
            if cancel is not None and cancel():
                raise CancelledError("batch validation cancelled")
            o = outcomes[i]
            t = time.perf_counter()
            try:
                if not (maps / "maps.json").is_file():
                    raise LumistageError(f"{maps}: no maps.json (reconstruct the session first: lumistage "
                                         f"batch reconstruct ... --out-root {root})")
                _validated(o, validate_session(folder, maps, None, device))
            except CancelledError:
                raise
            except Exception as exc:  # a bad session or maps folder: named, and the batch goes on
                o.status = "failed"
                known = isinstance(exc, LumistageError | OSError)
                o.error = str(exc) if known else f"{type(exc).__name__}: {exc}"
            finally:
                o.seconds = round(time.perf_counter() - t, 3)
            yield i, o, outcomes
    finally:
        write_report(root, outcomes, started)


def write_report(root: Path, outcomes: Sequence[ValidationOutcome], started: float) -> Path:
    done = [o for o in outcomes if o.status == "done"]
    doc: dict[str, Any] = {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "seconds": round(time.time() - started, 3),
        "counts": {s: sum(o.status == s for o in outcomes) for s in ("done", "failed", "not run")},
        # the library's least trustworthy scans first: they are the ones to look at or recapture
        "ranking": [o.session for o in sorted(done, key=lambda o: o.psnr_db_mean or 0.0)],
        "sessions": [asdict(o) for o in outcomes]}
    path = root / REPORT_NAME
    atomic_write_json(path, doc)
    return path
