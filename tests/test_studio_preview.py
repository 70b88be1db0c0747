"""Preview (issue 18): one display transform in every tab, and the viewport drawn without Qt's GL."""

from __future__ import annotations

import numpy as np
import pytest
from test_studio_state import fake_session, make_window

from app.studio.session_state import Step


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


def qimage_array(img) -> np.ndarray:
    from PySide6.QtGui import QImage

    img = img.convertToFormat(QImage.Format.Format_RGB888)
    arr = np.frombuffer(img.constBits(), np.uint8).reshape(img.height(), img.bytesPerLine())
    return arr[:, :img.width() * 3].reshape(img.height(), img.width(), 3).copy()


def test_compare_shows_its_renders_through_the_relight_exposure_and_tone(qtbot, tmp_path):
    from pipeline.maps.tonemap import display8
    from pipeline.physics.rig import load_rig

    w = make_window(qtbot, tmp_path, connect=False)
    fake_session(tmp_path / "sessions" / "with-maps", load_rig("mini"), maps=True)
    w.open_session(tmp_path / "sessions" / "with-maps")
    pre = w.panels[Step.PREVIEW]
    qtbot.waitUntil(lambda: pre.truth is not None, timeout=10_000)
    assert pre.relight is not None  # offscreen: the EGL-drawn viewport, not a blank GL widget
    pre.light_combo.setCurrentIndex(0)
    pre.compare_button.click()
    qtbot.waitUntil(lambda: pre.last_metrics is not None and not w.pool.active, timeout=60_000)
    ref, test = pre._comparison
    shown = qimage_array(pre.compare_canvases[0].image)
    np.testing.assert_array_equal(shown, display8(ref, 0.0, "filmic"))
    pre.exposure.setValue(-2.0)
    pre.tone.setCurrentIndex(pre.tone.findData("linear"))
    assert pre.relight.exposure() == -2.0 and pre.relight.tone() == "linear"
    darker = qimage_array(pre.compare_canvases[1].image)
    np.testing.assert_array_equal(darker, display8(test, -2.0, "linear"))
    assert darker.astype(float).mean() < display8(test, 0.0, "filmic").astype(float).mean()
    assert pre.diff_bar.hi == pytest.approx(0.25 * 2.0 ** 2)  # the difference's range follows too
    w.close()


def drop(widget, folder) -> None:
    from PySide6.QtCore import QMimeData, QPointF, Qt, QUrl
    from PySide6.QtGui import QDropEvent

    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(str(folder))])
    event = QDropEvent(QPointF(10, 10), Qt.DropAction.CopyAction, mime, Qt.MouseButton.LeftButton,
                       Qt.KeyboardModifier.NoModifier)
    widget.dropEvent(event)


def test_a_dropped_session_or_maps_folder_opens_and_anything_else_is_said(qtbot, tmp_path):
    from pipeline.acquisition.samples import builtin_sample
    from pipeline.maps.svbrdf import save_maps
    from pipeline.physics.rig import load_rig

    w = make_window(qtbot, tmp_path, connect=False)
    assert w.acceptDrops()
    fake_session(tmp_path / "sessions" / "dropped", load_rig("mini"))
    drop(w, tmp_path / "sessions" / "dropped")
    assert w.state.session_folder is not None and w.state.session_folder.name == "dropped"
    maps = save_maps(builtin_sample("leather", 16), tmp_path / "loose-maps")
    drop(w, maps)
    qtbot.waitUntil(lambda: w.state.maps_folder is not None and w.state.maps_folder.name == "loose-maps",
                    timeout=10_000)
    assert w.current_step() == Step.PREVIEW
    (tmp_path / "other").mkdir()
    drop(w, tmp_path / "other")
    qtbot.waitUntil(lambda: "neither a session (manifest.json) nor a maps folder" in w.error_label.text(),
                    timeout=5_000)
    qtbot.waitUntil(lambda: not w.pool.active, timeout=30_000)
    w.close()


def test_help_lists_the_keyboard_shortcuts_from_the_actions(qtbot, tmp_path):
    w = make_window(qtbot, tmp_path, connect=False)
    w.shortcuts_action.trigger()
    text = w.shortcuts_label.text()
    for keys in ("Ctrl+1", "Ctrl+7", "Ctrl+Q", "Ctrl+Shift+O", "Ctrl+.", "F1"):
        assert f"<b>{keys}</b>" in text, keys
    assert not w._shortcuts_window.isModal()
    qtbot.waitUntil(lambda: not w.pool.active, timeout=30_000)
    w.close()


def test_the_led_layout_has_a_value_bar_with_its_range(qtbot, tmp_path):
    w = make_window(qtbot, tmp_path, connect=False)
    bar = w.panels[Step.RIG].value_bar
    assert bar.labels() == ["1 PWM / 255", "0.5", "0"]
    bar.set_range(0.0, 0.25)
    assert bar.labels()[0].startswith("0.25")
    from pipeline.physics.layout_image import colormap

    np.testing.assert_array_equal(bar.colours, colormap(np.linspace(0.0, 1.0, 256)))  # the layout's map
    assert bar.colours[0].sum() < 10 and bar.colours[-1].min() > 100  # black at the bottom, yellow on top
    qtbot.waitUntil(lambda: not w.pool.active, timeout=30_000)
    w.close()


def test_the_capture_preview_shows_its_histogram_and_clipping(qtbot, tmp_path):
    from app.studio.panels.capture_panel import pattern_name
    from pipeline.physics.rig import load_rig

    w = make_window(qtbot, tmp_path, connect=False)
    cap = w.panels[Step.CAPTURE]
    frame = np.full((20, 30, 3), 800.0, np.float32)
    frame[:5] = 4095.0  # a quarter saturated
    frame[-2:] = 0.0  # a tenth dark
    cap._show_preview(frame)
    assert cap.histogram.data["clipped"] == pytest.approx(0.25)
    assert cap.histogram.data["dark"] == pytest.approx(0.1)
    assert "25.0 % clipped" in cap.histogram_label.text()
    shown = qimage_array(cap.preview.image)
    assert tuple(shown[0, 0]) == (255, 0, 255) and tuple(shown[10, 10]) != (255, 0, 255)
    cap.show_clipping.setChecked(False)
    assert tuple(qimage_array(cap.preview.image)[0, 0]) == (255, 255, 255)
    session = fake_session(tmp_path / "sessions" / "named", load_rig("mini"))
    assert pattern_name(session, 1) == "pattern 2 of 2"
    qtbot.waitUntil(lambda: not w.pool.active, timeout=30_000)
    w.close()


def test_the_capture_preview_meters_as_the_capture_does(qtbot, tmp_path):
    """With "meter automatically" the preview frame is taken at the metered exposure, so it shows
    what the capture will see; without it, at the set exposure (here far too long: saturated)."""
    w = make_window(qtbot, tmp_path)
    cap = w.panels[Step.CAPTURE]
    frames = []
    real = cap._show_preview
    cap._show_preview = lambda frame, *a, **k: (frames.append(frame), real(frame, *a, **k))
    cap.exposure_ms.setValue(cap.exposure_ms.maximum())
    for taken, metered in enumerate((True, False)):
        cap.auto_exposure.setChecked(metered)
        cap.preview_button.click()
        qtbot.waitUntil(lambda taken=taken: len(frames) > taken and not w.pool.busy(), timeout=60_000)
        clipped = float(np.mean(frames[-1] >= 4095 * 0.97))
        assert "ms, f/4: max" in cap.progress.text()  # the virtual camera's lens stop, wide open
        if metered:
            assert "metered as the capture meters" in cap.progress.text()
            assert clipped < 0.05 and frames[-1].max() > 400, (clipped, frames[-1].max())
        else:
            assert "shorten the exposure" in cap.progress.text() and clipped > 0.2
    qtbot.waitUntil(lambda: not w.pool.active, timeout=30_000)
    w.close()


def test_parameter_maps_zoom_pan_and_cursor_together(qtbot):
    from PySide6.QtCore import QPoint

    from pipeline.acquisition.samples import builtin_sample
    from widgets.map_viewer import MapViewer

    viewer = MapViewer()
    qtbot.addWidget(viewer)
    viewer.resize(900, 600)
    viewer.show()
    viewer.set_maps(builtin_sample("leather", 16), "leather")
    a, b = viewer.canvases["rho_d"], viewer.canvases["alpha"]
    middle = QPoint(a.width() // 2 + 1, a.height() // 2 + 1)  # just past the middle (odd sizes)
    assert a.pixel_at(middle) == (8, 8)
    a.set_view(4.0, 0.25, 0.25, emit=True)  # zoom on the top-left quarter of one map…
    assert (b.zoom, b.centre) == (4.0, (0.25, 0.25))  # …and every map follows
    assert a.pixel_at(middle) == (4, 4) == b.pixel_at(QPoint(b.width() // 2 + 1, b.height() // 2 + 1))
    a.hovered.emit(4, 5)  # the mouse over a texel of one map marks it on all
    assert all(c.cursor == (4, 5) for c in viewer.canvases.values())
    a.set_view(1.0, 0.5, 0.5, emit=True)
    assert b.zoom == 1.0 and a.pixel_at(middle) == (8, 8)
