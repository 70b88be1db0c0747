"""Step 7, Export: the maps in the formats ``pipeline.export`` offers (glTF, MaterialX, textures)."""

from __future__ import annotations

import logging
from pathlib import Path

from PySide6.QtWidgets import QComboBox, QFileDialog, QHBoxLayout, QLabel, QLineEdit, QPlainTextEdit, QPushButton

from app.studio.panels.base import Panel
from app.studio.parts import MissingPartError, has_part
from app.studio.session_state import Step, StepState

log = logging.getLogger("lumistage.studio.export")

# (format id, what the user reads, file suffix or "" for a folder)
KNOWN_FORMATS = (
    ("gltf", "glTF 2.0 (.gltf): textured quad, metal-rough + KHR_materials_anisotropy", ".gltf"),
    ("mtlx", "MaterialX (.mtlx) with its texture files", ".mtlx"),
    ("textures", "texture set (PNG + EXR, JSON stating each map's convention)", ""),
)


def export_formats() -> list[tuple[str, str, str]]:
    """The formats this build's ``pipeline.export`` can write."""
    if not has_part("pipeline.export"):
        return []
    import importlib

    pkg = importlib.import_module("pipeline.export")
    if hasattr(pkg, "FORMATS"):
        names = list(pkg.FORMATS)
        return [f for f in KNOWN_FORMATS if f[0] in names] + [
            (n, n, "") for n in names if n not in {k for k, _, _ in KNOWN_FORMATS}]
    out = []
    for fid, text, suffix in KNOWN_FORMATS:
        module = {"gltf": "pipeline.export.gltf", "mtlx": "pipeline.export.materialx",
                  "textures": "pipeline.export.textures"}[fid]
        if has_part(module) and hasattr(importlib.import_module(module), _writer_name(fid)):
            out.append((fid, text, suffix))
    return out


def _writer_name(fid: str) -> str:
    return {"gltf": "export_gltf", "mtlx": "export_materialx", "textures": "export_textures"}[fid]


def export_job(_token, maps_folder: Path, fid: str, out: Path):
    import importlib

    from pipeline.svbrdf import load_maps

    maps = load_maps(maps_folder)
    pkg = importlib.import_module("pipeline.export")
    if hasattr(pkg, "export_maps"):
        result = pkg.export_maps(maps, fid, out)
    else:
        module = {"gltf": "pipeline.export.gltf", "mtlx": "pipeline.export.materialx",
                  "textures": "pipeline.export.textures"}.get(fid)
        if module is None or not has_part(module):
            raise MissingPartError(f"export to {fid} is not available in this build")
        result = getattr(importlib.import_module(module), _writer_name(fid))(maps, out)
    path = Path(result) if isinstance(result, str | Path) else out
    files = sorted(str(p.relative_to(path.parent)) for p in ([path] if path.is_file() else path.rglob("*"))
                   if p.is_file())
    if path.is_file():
        files = sorted(str(p.name) for p in path.parent.iterdir() if p.is_file())
    return path, files


class ExportPanel(Panel):
    step = Step.EXPORT
    title = "7. Export"
    help_text = ("Write the maps for an artist's tools. Every format states its conventions "
                 "(linear or sRGB, OpenGL normals, roughness α); see docs/export.md.")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.format_combo = QComboBox()
        self.format_combo.setToolTip("File format to write")
        self.out_edit = QLineEdit()
        self.out_edit.setToolTip("Output file (glTF, MaterialX) or folder (texture set)")
        self.browse = QPushButton("…")
        self.export_button = QPushButton("Export")
        self.export_button.setToolTip("Write the maps in the chosen format")
        self.maps_label = QLabel("no maps yet — reconstruct (step 5) or File ▸ Open maps")
        self.result = QPlainTextEdit()
        self.result.setReadOnly(True)
        self.result.setPlaceholderText("the written files are listed here")
        r = QHBoxLayout()
        r.addWidget(QLabel("format"))
        r.addWidget(self.format_combo, 1)
        r2 = QHBoxLayout()
        r2.addWidget(QLabel("write to"))
        r2.addWidget(self.out_edit, 1)
        r2.addWidget(self.browse)
        r2.addWidget(self.export_button)
        self.body.addWidget(self.maps_label)
        self.body.addLayout(r)
        self.body.addLayout(r2)
        self.body.addWidget(self.result, 1)
        self.browse.clicked.connect(self._browse)
        self.format_combo.currentIndexChanged.connect(lambda _i: self._default_out())
        self.export_button.clicked.connect(self.export)
        self.state.maps_changed.connect(self._maps_changed)
        self.refresh_formats()
        self._maps_changed(None)

    def refresh_formats(self) -> None:
        self.format_combo.clear()
        formats = export_formats()
        for fid, text, suffix in formats:
            self.format_combo.addItem(text, (fid, suffix))
        if not formats:
            self.show_notice("Export is not available in this build: pipeline.export is missing.", "missing")
        else:
            self.show_notice("")

    def _maps_changed(self, folder) -> None:
        ok = folder is not None and self.format_combo.count() > 0
        self.export_button.setEnabled(ok)
        if folder is not None:
            self.maps_label.setText(f"maps <b>{Path(folder).name}</b> — {folder}")
            self._default_out()

    def _default_out(self) -> None:
        folder = self.state.maps_folder
        data = self.format_combo.currentData()
        if folder is None or data is None:
            return
        fid, suffix = data
        base = Path(folder).parent / "export"
        self.out_edit.setText(str(base / (f"{Path(folder).name}{suffix}" if suffix else fid)))

    def _browse(self) -> None:
        data = self.format_combo.currentData()
        if data and data[1]:
            path, _ = QFileDialog.getSaveFileName(self, "Export to", self.out_edit.text(), f"*{data[1]}")
        else:
            path = QFileDialog.getExistingDirectory(self, "Export to folder", self.out_edit.text())
        if path:
            self.out_edit.setText(path)

    def export(self) -> None:
        folder, data = self.state.maps_folder, self.format_combo.currentData()
        if folder is None or data is None:
            return
        out = Path(self.out_edit.text())
        self.export_button.setEnabled(False)
        self.mark(StepState.RUNNING, f"writing {data[0]}")
        self.ctx.run("export", export_job, folder, data[0], out, on_return=self._done,
                     on_error=lambda _e: self.mark(StepState.ATTENTION, "export failed"),
                     on_finish=lambda: self.export_button.setEnabled(True), context="Export")

    def _done(self, result) -> None:
        path, files = result
        self.result.setPlainText(f"wrote {path}\n" + "\n".join(f"  {f}" for f in files))
        log.info("exported %s", path)
        self.mark(StepState.DONE, f"{Path(path).name}")
