"""The reusable widgets take pipeline data types and show them faithfully."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt

from pipeline.maps.svbrdf import SvbrdfMaps


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))


def small_maps(h: int = 12, w: int = 16) -> SvbrdfMaps:
    rng = np.random.default_rng(1)
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1
    tangent = np.zeros((h, w, 3), np.float32)
    tangent[..., 0] = 1
    return SvbrdfMaps(normal=normal, tangent=tangent,
                      alpha_x=rng.uniform(0.05, 0.5, (h, w)).astype(np.float32),
                      alpha_y=rng.uniform(0.05, 0.5, (h, w)).astype(np.float32),
                      rho_d=rng.uniform(0, 1, (h, w, 3)).astype(np.float32),
                      rho_s=rng.uniform(0, 1, (h, w, 3)).astype(np.float32),
                      extent_mm=(-40.0, -30.0, 40.0, 30.0))


@pytest.mark.parametrize("scale", [0.7, 0.25])
def test_led_layout_picture_is_the_pipeline_picture(mini_rig, scale):
    from pipeline.physics.layout_image import colormap, layout_image
    from widgets.led_layout_view import layout_geometry, paint_layout

    values = np.random.default_rng(0).uniform(0, 1, mini_rig.num_leds)
    colours = colormap(values)
    expected = layout_image(mini_rig, colours, scale=scale, margin=12)
    got = paint_layout(layout_geometry(mini_rig, scale), colours)
    assert got.shape == expected.shape
    assert np.array_equal(got, expected)


def test_led_layout_hover_names_led_board_and_value(qtbot, mini_rig):
    from widgets.led_layout_view import LedLayoutView

    values = np.linspace(0, 1, mini_rig.num_leds)
    view = LedLayoutView(mini_rig, values)
    qtbot.addWidget(view)
    view.resize(600, 560)
    view.show()
    qtbot.waitExposed(view)
    for index in (0, 97, 300, mini_rig.num_leds - 1):
        centre = view.led_center(index)
        assert view.led_at(centre) == index
        with qtbot.waitSignal(view.hovered, timeout=2000) as blocker:
            qtbot.mouseMove(view, centre)
        assert blocker.args == [index]
        board, row, col = mini_rig.led_location(index)
        assert view.toolTip() == (f"LED {index} — board {board}, row {row}, column {col} — "
                                  f"value {values[index]:.4g}")
    assert view.led_at(QPoint(1, 1)) == -1
    with pytest.raises(ValueError, match="640"):
        view.set_values(np.zeros(10))


def test_led_layout_click_picks_an_led(qtbot, mini_rig):
    from widgets.led_layout_view import LedLayoutView

    view = LedLayoutView(mini_rig)
    qtbot.addWidget(view)
    view.resize(500, 460)
    view.show()
    qtbot.waitExposed(view)
    with qtbot.waitSignal(view.clicked, timeout=2000) as blocker:
        qtbot.mouseClick(view, Qt.MouseButton.LeftButton, pos=view.led_center(123))
    assert blocker.args == [123]


def test_pattern_gallery_learned_beside_pca_float_and_8bit(qtbot, mini_rig):
    from widgets.pattern_gallery import PatternGallery, quantize8

    rng = np.random.default_rng(2)
    learned = rng.uniform(-0.1, 1.1, (4, mini_rig.num_leds))
    pca = rng.uniform(0, 1, (4, mini_rig.num_leds))
    gallery = PatternGallery(thumb_width=120)
    qtbot.addWidget(gallery)
    gallery.set_patterns(mini_rig, {"learned": (learned, None), "PCA": (None, quantize8(pca))})
    qtbot.waitUntil(lambda: gallery.complete, timeout=5000)
    assert len(gallery.views) == 8
    assert gallery.eight_bit
    v = gallery.views[("learned", 2)].values
    assert np.allclose(v, np.round(np.clip(learned[2], 0, 1) * 255) / 255)
    gallery.float_button.setChecked(True)
    assert np.allclose(gallery.views[("learned", 2)].values, np.clip(learned[2], 0, 1))
    # a set with only 8-bit values shows the same in both views
    assert np.allclose(gallery.views[("PCA", 0)].values, quantize8(pca)[0] / 255)
    with pytest.raises(ValueError, match="patterns must be"):
        gallery.set_patterns(mini_rig, {"bad": (np.zeros((2, 5)), None)})


def test_image_stack_browse_and_read_out(qtbot):
    from widgets.image_stack_view import ImageStackView

    view = ImageStackView()
    qtbot.addWidget(view)
    imgs = [np.full((20, 30, 3), 0.1 * (i + 1), np.float32) for i in range(3)]
    loads = []
    view.set_items([(f"pattern {i + 1}", (lambda i=i: loads.append(i) or imgs[i])) for i in range(3)])
    assert view.slider.maximum() == 2
    assert loads == [0]  # lazily read: only what is shown
    view.slider.setValue(2)
    assert "3 / 3: pattern 3" in view.label.text()
    assert view.canvas.image.width() == 30
    view.resize(300, 300)
    view.show()
    qtbot.waitExposed(view)
    view._hover(5, 7)
    assert "0.3" in view.readout.text()
    view.append("pattern 4", np.zeros((20, 30, 3), np.float32))
    assert view.slider.maximum() == 3 and view.current() == 3


def test_map_viewer_shows_every_map_and_reads_values(qtbot):
    from widgets.map_viewer import MAP_NAMES, MapViewer

    maps = small_maps()
    viewer = MapViewer()
    qtbot.addWidget(viewer)
    viewer.set_maps(maps, "test")
    for name in MAP_NAMES:
        img = viewer.canvases[name].image
        assert (img.width(), img.height()) == (16, 12)
    assert "16 x 12 texels" in viewer.status.text() and "80.0 x 60.0 mm" in viewer.status.text()
    viewer._hover(3, 4)
    assert f"αx {maps.alpha_x[3, 4]:.3f}" in viewer.readout.text()
    viewer.mode.setCurrentIndex(viewer.mode.findData("alpha"))
    assert not viewer.canvases["rho_d"].isVisibleTo(viewer)
    assert viewer.canvases["alpha"].isVisibleTo(viewer)


def test_loss_plot_accumulates_series(qtbot):
    from widgets.loss_plot import LossPlot

    plot = LossPlot()
    qtbot.addWidget(plot)
    for step, v in ((100, 2.0), (200, 1.5), (300, 0.0), (400, float("nan")), (500, 1.0)):
        plot.add_point(step, v)
    plot.add_point(200, 1.7, "validation")
    assert plot.series["train"] == ([100.0, 200.0, 500.0], [2.0, 1.5, 1.0])
    x, _y = plot.curves["train"].getData()
    assert list(x) == [100.0, 200.0, 500.0]
    assert plot.series["validation"] == ([200.0], [1.7])
    plot.clear()
    assert not plot.series


def test_step_list_states(qtbot):
    from widgets.step_list import StepList

    steps = StepList(["Rig", "Calibrate", "Patterns"])
    qtbot.addWidget(steps)
    steps.set_state(0, "done", "mini on virtual rig")
    steps.set_state(2, "needs attention")
    assert steps.item(0).text() == "1. Rig\n     mini on virtual rig"
    assert "needs attention" in steps.item(2).text()
    assert "Ctrl+3" in steps.item(2).toolTip()
    with pytest.raises(ValueError):
        steps.set_state(1, "finished")
