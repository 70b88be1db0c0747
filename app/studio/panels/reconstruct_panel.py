"""Step 5, Reconstruct: decode every pixel with the session's model and fit the BRDF, into maps.

Runs ``pipeline.reconstruct.reconstruct_session`` on a worker with its progress and cancel
callbacks; a cancelled run resumes (the pipeline keeps finished chunks). When the session holds
validation photographs the same job validates the maps (``pipeline.validation``) and the step
shows the overall score; otherwise it says how to add them. With a cluster
address in the settings, the chunks are fitted on that Dask cluster (docs/distributed.md)
and the panel links its dashboard.
"""

from __future__ import annotations

import html
import logging
from pathlib import Path

from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
)

from app.studio.panels.base import Panel, ProgressWithEta
from app.studio.parts import need_attr
from app.studio.session_state import Step, StepState
from app.studio.wrapping import breakable_html
from widgets.map_viewer import MapViewer

log = logging.getLogger("lumistage.studio.reconstruct")


def progress_numbers(value) -> tuple[int, int, str] | None:
    """(done, total, message) from what a pipeline progress callback passes."""
    if isinstance(value, tuple) and len(value) >= 2 and all(isinstance(v, int | float) for v in value[:2]):
        msg = str(value[2]) if len(value) > 2 else ""
        return int(value[0]), int(value[1]), msg
    done, total = getattr(value, "done", None), getattr(value, "total", None)
    if done is not None and total is not None:
        return int(done), int(total), str(getattr(value, "message", "") or "")
    return None


def cluster_job(token, cluster: dict, session: Path, out: Path, device: str, refine: bool, noise: float,
                isotropic_test: bool = True):
    """Worker job on the Dask cluster ``cluster`` (address, tls_ca_file, tls_cert, tls_key): first
    yields ("cluster", description, dashboard link or None), then the reconstruction's events."""
    from pipeline.distributed import ClusterOptions, DaskRunner, open_cluster
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_steps

    opts = ClusterOptions(scheduler=cluster["address"], tls_ca_file=cluster.get("tls_ca_file") or None,
                          tls_cert=cluster.get("tls_cert") or None, tls_key=cluster.get("tls_key") or None)
    with open_cluster(opts) as c:
        yield ("cluster", c.description, c.dashboard_link)
        yield from reconstruct_steps(session, out, "cpu", cancel=token.cancelled, resume=True, refine=refine,
                                     noise=noise, runner=DaskRunner(c, device), isotropic_test=isotropic_test)
    return out, load_maps(out)


def reconstruct_job(token, session: Path, out: Path, device: str, refine: bool = True, noise: float = 0.01,
                    cluster: dict | None = None, isotropic_test: bool = True):
    """Worker job: the pipeline's reconstruction generator (each event a progress report and a
    cancel point), or its callback form when only that exists."""
    from app.studio.parts import has_part

    need_attr("pipeline.reconstruct", "reconstruct_session", "Reconstruction")
    import pipeline.reconstruct as rec

    if cluster and cluster.get("address"):
        folder, _ = yield from cluster_job(token, cluster, session, out, device, refine, noise,
                                           isotropic_test)
    elif has_part("pipeline.reconstruct") and hasattr(rec, "reconstruct_steps"):
        yield from rec.reconstruct_steps(session, out, device, cancel=token.cancelled, resume=True,
                                         refine=refine, noise=noise, isotropic_test=isotropic_test)
        folder = out
    else:
        folder = Path(rec.reconstruct_session(session, out, device=device, progress=token.progress,
                                              cancel=token.cancelled, resume=True, refine=refine,
                                              noise=noise))
    from pipeline.maps.svbrdf import load_maps

    maps = load_maps(folder)
    yield (1, 1, "validating against the held-out photographs")
    try:
        line = validation_summary(session, folder, run=True)
    except Exception as exc:  # the maps are written either way; the step says why there is no score
        log.warning("validation: %s", exc)
        line = f"validation failed: {exc}"
    return folder, maps, line


def validation_summary(session: Path, maps_folder: Path, run: bool = False) -> str:
    """One line for the step: the maps' overall validation score (validating first with ``run``),
    or how to get one."""
    from pipeline.acquisition.session import Session, no_validation_message
    from pipeline.validation.report import read_validation, validate_session

    s = Session.open(session)
    if not s.validation_count:
        return no_validation_message(s.folder)
    if s.validation_missing():
        return (f"{len(s.validation_missing())} validation photographs are missing: lumistage capture "
                f"--resume --out {s.folder}")
    if run:
        report = validate_session(session, maps_folder)
    elif (Path(maps_folder) / "validation.json").exists():
        report = read_validation(maps_folder)
    else:
        return f"{s.validation_count} validation photographs: not validated yet (Preview ▸ Validate)"
    o = report["overall"]
    return (f"validation: PSNR {o['psnr_db_mean']:.2f} dB, SSIM {o['ssim_mean']:.3f} over {o['photographs']} "
            "held-out photographs")


class ReconstructPanel(Panel):
    step = Step.RECONSTRUCT
    title = "5. Reconstruct"
    help_text = ("<b>Reconstruct</b> turns the session's photographs into SVBRDF maps: every pixel's "
                 "measurements are decoded into a lumitexel and fitted with an anisotropic GGX BRDF. "
                 "Cancel keeps finished work; Reconstruct again continues.")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.worker = None
        self.session_label = QLabel("no session — capture one in step 4 or open one (Ctrl+O)")
        self.out_edit = QLineEdit()
        self.out_edit.setToolTip("Where the maps folder is written (default: the session's maps/)")
        self.device = QComboBox()
        self.device.addItem("auto (CUDA when present)", "auto")
        self.device.addItem("CPU", "cpu")
        self.device.setToolTip("Where decode and fit run")
        self.refine = QCheckBox("refine against the photographs")
        self.refine.setChecked(True)
        self.refine.setToolTip("After fitting the decoded lumitexels, fit each pixel again to its own "
                               "measurements until the residual reaches the noise level "
                               "(docs/reconstruction.md). Off: the paper's method alone.")
        self.noise = QDoubleSpinBox()
        self.noise.setRange(0.0, 20.0)
        self.noise.setDecimals(2)
        self.noise.setSingleStep(0.25)
        self.noise.setValue(1.0)
        self.noise.setSuffix(" % noise")
        self.noise.setToolTip("Relative noise of the photographs; the refinement stops there")
        self.refine.toggled.connect(self.noise.setEnabled)
        self.prefer_isotropic = QCheckBox("prefer isotropic")
        self.prefer_isotropic.setChecked(True)
        self.prefer_isotropic.setToolTip(
            "Keep an isotropic highlight wherever a stretched one does not fit the photographs "
            "significantly better (a likelihood-ratio test at 5 %). Off: every texel anisotropic, "
            "for materials known to be brushed or woven (docs/reconstruction.md)")
        self.refine.toggled.connect(self.prefer_isotropic.setEnabled)
        self.cluster_edit = QLineEdit(self.ctx.settings.get("cluster_address"))
        self.cluster_edit.setPlaceholderText("this PC")
        self.cluster_edit.setToolTip("Dask scheduler to fit on (tls://HOST:PORT), kept in the settings; "
                                     "empty: this PC. TLS files: the cluster_tls_* settings or Dask's "
                                     "configuration (docs/distributed.md)")
        self.cluster_edit.editingFinished.connect(
            lambda: self.ctx.settings.set("cluster_address", self.cluster_edit.text().strip()))
        self.dashboard = QLabel("")
        self.dashboard.setOpenExternalLinks(True)
        self.start_button = QPushButton("Reconstruct")
        self.start_button.setToolTip("Decode and fit every pixel of the session")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.progress = ProgressWithEta()
        self.validation_label = QLabel("")
        self.validation_label.setWordWrap(True)
        self.validation_label.setToolTip("The maps rendered under the session's held-out validation "
                                         "photographs' lights and compared with them (docs/validation.md)")
        self.viewer = MapViewer()
        r = QHBoxLayout()
        r.addWidget(QLabel("maps folder"))
        r.addWidget(self.out_edit, 2)
        r.addWidget(QLabel("cluster"))  # beside the folder: the settings row must fit 1024 px
        r.addWidget(self.cluster_edit, 1)
        r.addWidget(self.device)  # where it runs, beside the cluster (the second row is full at 1024 px)
        r2 = QHBoxLayout()  # a second row: one row of all the settings needs ~830 px
        r2.addWidget(self.refine)
        r2.addWidget(self.noise)
        r2.addWidget(self.prefer_isotropic)
        r2.addStretch(1)
        r2.addWidget(self.start_button)
        r2.addWidget(self.cancel_button)
        self.session_label.setWordWrap(True)
        self.body.addWidget(self.session_label)
        self.body.addLayout(r)
        self.body.addLayout(r2)
        self.body.addWidget(self.dashboard)
        self.body.addWidget(self.progress)
        self.body.addWidget(self.validation_label)
        self.body.addWidget(self.viewer, 1)
        self.start_button.clicked.connect(self.start)
        self.cancel_button.clicked.connect(self.cancel)
        self.state.session_changed.connect(self._session_changed)
        self._session_changed(None)

    def _session_changed(self, folder) -> None:
        if folder is None:
            self.start_button.setEnabled(False)
            return
        self.session_label.setText(f"session <b>{html.escape(Path(folder).name)}</b> — "
                                   f"{breakable_html(folder)}")
        self.out_edit.setText(str(Path(folder) / "maps"))
        self.start_button.setEnabled(self.worker is None)
        if (Path(folder) / "maps" / "maps.json").exists():
            self._load_existing(Path(folder) / "maps")
        else:
            self.viewer.clear()
            self.validation_label.setText("")
            self.progress.end("not reconstructed yet")
            if self.state.step_state(Step.RECONSTRUCT) != StepState.RUNNING:
                self.mark(StepState.NOT_STARTED, "")
            if self.state.maps_folder is not None:
                self.state.set_maps(None)  # the previous session's maps are not this session's

    def _load_existing(self, folder: Path) -> None:
        from pipeline.maps.svbrdf import load_maps

        try:
            maps = load_maps(folder)
        except Exception as exc:
            self.ctx.sink.report(exc, "Reading the maps")
            return
        self.viewer.set_maps(maps, folder.name)
        self.state.set_maps(folder)
        self._show_validation(self.state.session_folder, folder)
        self.mark(StepState.DONE, "maps on disk")

    def _show_validation(self, session, folder: Path, line: str | None = None) -> None:
        if line is None and session is not None:
            try:
                line = validation_summary(Path(session), folder)
            except Exception as exc:
                log.warning("validation summary: %s", exc)
                line = ""
        self.validation_label.setText(line or "")

    def start(self) -> None:
        folder = self.state.session_folder
        if folder is None:
            return
        out = Path(self.out_edit.text() or folder / "maps")
        device = self.device.currentData()
        if device == "auto" and not self.cluster_edit.text().strip():  # (on a cluster: each worker's)
            import torch

            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.progress.begin(1, "reconstruction")
        self.start_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        self.mark(StepState.RUNNING, "decoding and fitting")
        refine, noise = self.refine.isChecked(), self.noise.value() / 100.0
        isotropic_test = self.prefer_isotropic.isChecked()
        settings = self.ctx.settings
        settings.set("cluster_address", self.cluster_edit.text().strip())
        cluster = {k: settings.get(f"cluster_{k}") for k in ("address", "tls_ca_file", "tls_cert", "tls_key")}
        self.dashboard.setText("")
        log.info("reconstructing %s into %s on %s (refine %s, noise %g, isotropy test %s, cluster %s)",
                 folder, out, device, refine, noise, isotropic_test, cluster["address"] or "none")
        self.worker = self.ctx.run("reconstruct", reconstruct_job, folder, out, device, refine, noise,
                                   cluster, isotropic_test,
                                   on_yield=self._progress, on_return=self._done,
                                   on_cancel=lambda: self._stopped("cancelled — Reconstruct continues"),
                                   on_error=lambda _e: self._stopped("failed — see the message above"),
                                   on_finish=self._finished, context="Reconstruction")

    def _progress(self, value) -> None:
        if isinstance(value, tuple) and value[:1] == ("cluster",):
            _, what, link = value
            self.dashboard.setText(f'{what}: <a href="{link}">dashboard</a>' if link else what)
            return
        numbers = progress_numbers(value)
        if numbers is not None:
            self.progress.report(*numbers)

    def _done(self, result) -> None:
        folder, maps, validation = result
        self.viewer.set_maps(maps, Path(folder).name)
        self._show_validation(None, Path(folder), validation)
        self.progress.end(f"maps written to {folder}")
        self.state.set_maps(Path(folder))
        log.info("maps written: %s", folder)
        self.mark(StepState.DONE, f"{maps.shape[1]} x {maps.shape[0]} texels")

    def _stopped(self, why: str) -> None:
        self.progress.end(why)
        self.mark(StepState.ATTENTION, why.split(" — ")[0])

    def _finished(self) -> None:
        self.worker = None
        self.start_button.setEnabled(self.state.session_folder is not None)
        self.cancel_button.setEnabled(False)

    def cancel(self) -> None:
        if self.worker is not None:
            self.worker.cancel()

    def shutdown(self) -> None:
        self.cancel()
