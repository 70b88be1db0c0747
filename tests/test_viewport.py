"""The relight viewport's shaders against pipeline.maps.render, headless (EGL) and in the Qt widget."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.maps.metrics import compare_renders, psnr
from pipeline.maps.render import DiskLight, PointLight, render_maps

moderngl = pytest.importorskip("moderngl")

LIGHTS = [
    PointLight((30.0, -40.0, 150.0)),
    PointLight((-80.0, 60.0, 90.0), 2.0e5, (0.5, -0.3, -1.0)),
    DiskLight((60.0, 20.0, 160.0), 40.0),
    DiskLight((-50.0, -90.0, 120.0), 15.0, 8.0e4),
]


@pytest.fixture(scope="module")
def gl():
    from widgets.gl_renderer import standalone

    try:
        ctx, renderer = standalone()  # EGL without a display, GLX under Xvfb (see default_backend)
    except Exception as exc:  # pragma: no cover - depends on the machine's GL
        pytest.skip(f"no EGL context: {exc}")
    yield renderer
    renderer.release()
    ctx.release()


@pytest.fixture(scope="module")
def maps():
    from test_render import random_maps

    m = random_maps(40, 56, seed=7)
    m.rho_s[::3] *= 0.0  # some purely diffuse rows, some shiny ones
    m.alpha_x[5:9] = m.alpha_y[5:9] = 0.02
    return m


@pytest.mark.parametrize("light", LIGHTS, ids=["point", "led-like", "disk", "small-disk"])
def test_texel_space_matches_render_maps(gl, maps, light):
    view = (10.0, -180.0, 210.0)
    gl.set_maps(maps)
    gl.set_light(light)
    got = gl.render_texel_space(view)
    ref = render_maps(maps, light, view)
    assert got.shape == ref.shape and ref.max() > 0
    assert psnr(ref, got, peak=float(ref.max())) >= 40.0
    assert compare_renders(ref, got)["psnr_db"] >= 40.0
    # a different view is a different image: the comparison can fail
    other = render_maps(maps, light, (150.0, 100.0, 80.0))
    assert psnr(ref, other, peak=float(ref.max())) < 40.0


def test_egl_context_without_display_matches_render_maps(tmp_path, maps):
    """The headless path proper: a fresh process with no DISPLAY, EGL forced."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from pipeline.maps.svbrdf import save_maps

    save_maps(maps, tmp_path / "maps", previews=False)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-m", "widgets.gl_renderer", str(tmp_path / "maps"), "egl"],
                         cwd=root, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    values = [float(line.split()[-1]) for line in out.stdout.splitlines() if "psnr_db" in line]
    assert len(values) == 4 and min(values) >= 40.0, out.stdout


def test_masked_texels_are_black(gl, maps):
    m = maps
    m2 = type(m)(**{**m.__dict__, "mask": np.ones(m.shape, bool)})
    m2.mask[:, :10] = False
    gl.set_maps(m2)
    gl.set_light(LIGHTS[0])
    got = gl.render_texel_space((0.0, -200.0, 200.0))
    assert np.all(got[:, :10] == 0) and got[:, 10:].max() > 0


def test_view_image_shows_the_plane_and_light(gl, maps):
    from widgets.gl_renderer import OrbitCamera

    gl.set_maps(maps)
    gl.set_light(PointLight((0.0, 0.0, 150.0)))
    cam = OrbitCamera(distance_mm=300.0)
    img = gl.render_view_image((160, 120), cam)
    assert img.shape == (120, 160, 3)
    centre = img[50:70, 70:90].astype(float).mean()
    corner = img[:5, :5].astype(float).mean()
    assert centre > corner + 20  # the lit plane is in the middle, background at the corners
    brighter = gl.render_view_image((160, 120), cam, exposure_stops=2.0, markers=False)
    assert brighter[50:70, 70:90].astype(float).mean() > centre


def test_orbit_camera_ray_hits_the_target():
    from widgets.gl_renderer import OrbitCamera

    cam = OrbitCamera.from_position((0.0, -200.0, 200.0))
    np.testing.assert_allclose(cam.eye(), [0, -200, 200], atol=1e-9)
    origin, d = cam.ray(0.0, 0.0, 4 / 3)
    s = -origin[2] / d[2]
    np.testing.assert_allclose(origin + s * d, [0, 0, 0], atol=1e-6)


def test_relight_view_widget(qtbot):
    from PySide6.QtGui import QGuiApplication

    if QGuiApplication.platformName() in ("offscreen", "minimal"):
        pytest.skip("QOpenGLWidget needs a real (X or Xvfb) platform")
    from test_render import random_maps

    from widgets.relight_view import RelightView

    view = RelightView()
    qtbot.addWidget(view)
    view.resize(320, 240)
    view.show()
    qtbot.waitExposed(view)
    view.set_maps(random_maps(20, 28, seed=8))
    view.set_view((0.0, -200.0, 200.0))
    first = view.grab_image()
    assert first.width() > 0
    with qtbot.waitSignal(view.light_moved, timeout=1000) as blocker:
        view.set_point_light((-60.0, 50.0, 120.0))
    assert blocker.args == [-60.0, 50.0, 120.0]
    second = view.grab_image()
    assert first != second  # moving the light changes the picture
    with qtbot.waitSignal(view.light_moved, timeout=1000):
        qtbot.mousePress(view, __import__("PySide6.QtCore", fromlist=["Qt"]).Qt.MouseButton.LeftButton,
                         pos=view.rect().center())
    x, y, z = view.light().position
    assert z == 120.0 and abs(x) < 15 and abs(y) < 15  # above the plane point under the mouse
    view.set_disk_light((0.0, 0.0, 150.0), 30.0)
    view.set_exposure(1.0)
    view.orbit(20.0, -10.0)
    assert abs(view.camera().azimuth_deg - (-70.0)) < 1e-9
    assert not view.grab_image().isNull()


@pytest.mark.parametrize("tone", ["filmic", "linear"])
def test_the_viewport_tone_maps_as_pipeline_tonemap(gl, maps, tone):
    """The shader's display transform is pipeline.maps.tonemap's (the Compare tab's pictures)."""
    from pipeline.maps.tonemap import display

    view = (10.0, -180.0, 210.0)
    gl.set_maps(maps)
    gl.set_light(LIGHTS[0])
    ref = render_maps(maps, LIGHTS[0], view)
    stops = float(np.log2(0.5 / np.percentile(ref, 90)))  # highlights a few stops over white
    got = gl.render_texel_space(view, exposure_stops=stops, tone=tone)
    want = display(ref, stops, tone)
    assert float(np.abs(got - want).max()) < 2.0 / 255
    other = display(ref, stops, "linear" if tone == "filmic" else "filmic")
    assert float(np.abs(other - want).max()) > 10.0 / 255  # the two curves differ: the test can fail


def test_filmic_rolls_highlights_off_and_linear_clips():
    from pipeline.errors import LumistageError
    from pipeline.maps.tonemap import tone_curve

    x = np.array([0.0, 0.18, 1.0, 4.0, 16.0])
    filmic, linear = tone_curve(x, "filmic"), tone_curve(x, "linear")
    assert np.all(np.diff(filmic) > 0) and filmic[-1] <= 1.0 and filmic[2] < 0.85
    np.testing.assert_allclose(linear, [0.0, 0.18, 1.0, 1.0, 1.0], rtol=1e-6)
    with pytest.raises(LumistageError, match="unknown tone map"):
        tone_curve(x, "reinhard")


def _settled(qtbot, view):
    """The widget's picture once its banded frame is whole (a paint starts it)."""
    view.grab()
    qtbot.waitUntil(view.is_frame_current, timeout=10000)
    return view.grab().toImage()


@pytest.mark.parametrize("surface", ["flat", "sphere", "cloth"])
def test_a_frame_drawn_in_bands_is_the_whole_frame(gl, maps, surface):
    from widgets.banded_render import BandedFrame
    from widgets.gl_renderer import OrbitCamera

    gl.set_maps(maps)
    gl.set_light(PointLight((20.0, -30.0, 150.0)))
    gl.set_surface(surface, None)
    camera = OrbitCamera()
    try:
        whole = gl.render_view_image((160, 123), camera, 0.5)
        for bands in (1, 3, 7):
            frame = BandedFrame(gl, (160, 123), camera, 0.5, "filmic", bands)
            steps = 1
            while not frame.step():
                steps += 1
            assert steps == bands
            np.testing.assert_array_equal(frame.image(), whole)
    finally:
        gl.set_surface("flat", None)


def test_the_shader_warm_up_leaves_the_renderer_as_it_found_it(gl, maps):
    """The splash draws every kind of frame once (widgets.relight_view.warm_up); the user's frames
    after it are the same pixels as without it, in the surface and lighting they had."""
    from pipeline.maps.envmap import EnvironmentLights
    from widgets.gl_renderer import OrbitCamera
    from widgets.relight_view import warm_up

    camera = OrbitCamera()
    gl.set_maps(maps)
    gl.set_light(PointLight((20.0, -30.0, 150.0)))
    gl.set_surface("cloth", 12.0)
    try:
        before = gl.render_view_image((96, 64), camera, 0.5)
        warm_up(gl)
        assert (gl.surface, gl.tile_mm, gl.environment) == ("cloth", 12.0, None)
        gl.set_maps(maps)  # as the viewport does when the shared renderer holds other maps
        np.testing.assert_array_equal(gl.render_view_image((96, 64), camera, 0.5), before)
        gl.set_environment(EnvironmentLights(np.array([[0.0, 0.0, 1.0]]), np.array([[5.0, 5.0, 5.0]])))
        assert not np.array_equal(gl.render_view_image((96, 64), camera, 0.5), before)  # can fail
    finally:
        gl.set_environment(None)
        gl.set_surface("flat", None)


def test_bands_follow_the_last_frames_cost():
    from widgets.banded_render import BAND_BUDGET_S, MAX_BANDS, MIN_BANDS, bands_for

    assert bands_for(None, 600) == 8
    assert bands_for(0.5 * BAND_BUDGET_S, 600) == MIN_BANDS  # the next frame may cost more
    assert bands_for(10.5 * BAND_BUDGET_S, 600) == 11
    assert bands_for(100.0, 600) == MAX_BANDS
    assert bands_for(100.0, 3) == 3  # never more bands than rows


def test_image_viewport_draws_between_events_and_keeps_the_last_frame(qtbot, maps):
    """A new frame is drawn a band per turn of the event loop; the old one stays meanwhile, and a
    change in the middle of a frame starts the frame of the new view."""
    from widgets.relight_view import RelightImageView

    view = RelightImageView()
    qtbot.addWidget(view)
    view.resize(200, 150)
    view.show()
    view.set_maps(maps)
    first = _settled(qtbot, view)
    view._frame_seconds = 1.0  # pretend a slow GL: the next frame needs many bands
    view.set_exposure(-2.0)
    view.grab()  # the paint starts the frame: one band at most is drawn before it returns
    assert view._pending is not None and len(view._pending.rows) > 4
    assert not view.is_frame_current()
    assert view.grab().toImage() == first  # the last whole frame is still what is painted
    qtbot.wait(1)
    view.set_exposure(-4.0)  # mid-frame
    qtbot.waitUntil(view.is_frame_current, timeout=10000)
    assert view._frame_key == view._key()
    darker = view.grab().toImage()
    assert darker != first


def test_software_gl_gets_the_banded_image_view(qtbot, monkeypatch):
    """Under X with a GPU the QOpenGLWidget; with GL on the CPU the view that draws in bands."""
    import widgets.relight_view as rv

    assert rv.is_software_renderer("llvmpipe (LLVM 15.0.6, 256 bits)")
    assert rv.is_software_renderer("Mesa X11 Software Rasterizer") and rv.is_software_renderer("softpipe")
    assert not rv.is_software_renderer("NVIDIA GeForce RTX 4070/PCIe/SSE2")
    assert not rv.is_software_renderer("AMD Radeon RX 7800 XT (radeonsi, navi32, LLVM 17.0.6)")

    class X11:
        @staticmethod
        def platformName() -> str:
            return "xcb"

    monkeypatch.setattr(rv, "QGuiApplication", X11)
    for software, kind in ((True, rv.RelightImageView), (False, rv.RelightView)):
        monkeypatch.setattr(rv, "software_gl", lambda software=software: software)
        view = rv.make_relight_view()
        qtbot.addWidget(view)
        assert type(view) is kind


def test_image_viewport_renders_without_qt_gl(qtbot, maps):
    """On Qt's offscreen platform the studio's viewport is drawn through EGL: not blank."""
    from PySide6.QtGui import QGuiApplication, QImage

    from widgets.relight_view import RelightImageView, make_relight_view

    if QGuiApplication.platformName() == "offscreen":
        assert isinstance(make_relight_view(), RelightImageView)
    view = RelightImageView()
    qtbot.addWidget(view)
    view.resize(320, 240)
    view.show()
    view.set_maps(maps)
    view.set_view((0.0, -200.0, 200.0))
    view.set_point_light((0.0, 0.0, 150.0))
    img = _settled(qtbot, view).convertToFormat(QImage.Format.Format_RGB888)
    arr = np.frombuffer(img.constBits(), np.uint8).reshape(img.height(), img.bytesPerLine())
    arr = arr[:, :img.width() * 3].reshape(img.height(), img.width(), 3).astype(float)
    assert arr[100:140, 140:180].mean() > arr[:5, :5].mean() + 20  # the lit plane, not the background
    marker = (arr[..., 0] > 200) & (arr[..., 1] > 160) & (arr[..., 2] < 90)
    assert marker.sum() > 20  # the light's yellow marker is drawn
    before = arr.copy()
    view.set_exposure(-3.0)
    img2 = _settled(qtbot, view).convertToFormat(QImage.Format.Format_RGB888)
    arr2 = np.frombuffer(img2.constBits(), np.uint8).reshape(img2.height(), img2.bytesPerLine())
    assert arr2[100:140, 140 * 3:180 * 3].mean() < before[100:140, 140:180].mean()  # darker


@pytest.mark.parametrize("name", ["studio", "sky"])
def test_image_based_lighting_matches_the_cpu_reference(gl, maps, name):
    from pipeline.maps.envmap import median_cut, procedural, render_environment

    env = median_cut(procedural(name, 128), 32)
    view = (10.0, -180.0, 210.0)
    gl.set_maps(maps)
    gl.set_light(PointLight((0.0, 0.0, 150.0), 1e-6))  # the key light off (almost)
    gl.set_environment(env)
    try:
        got = gl.render_texel_space(view)
    finally:
        gl.set_environment(None)
    ref = render_environment(maps, env, view)
    assert ref.max() > 0
    assert psnr(ref, got, peak=float(ref.max())) >= 40.0
    turned = render_environment(maps, env.rotated(90.0), view)
    assert psnr(ref, turned, peak=float(ref.max())) < 40.0  # another lighting: the test can fail


def test_median_cut_keeps_the_energy_and_finds_the_sun():
    from pipeline.maps.envmap import directions, median_cut, procedural

    env = procedural("sky", 128)
    lights = median_cut(env, 64)
    _, solid = directions(*env.shape[:2])
    np.testing.assert_allclose(lights.radiance.sum(axis=0), (env * solid[..., None]).sum(axis=(0, 1)),
                               rtol=1e-6)
    sun = np.array([0.4, -0.5, 0.77]) / np.linalg.norm([0.4, -0.5, 0.77])
    brightest = lights.directions[np.argmax(lights.radiance.sum(axis=1))]
    assert float(brightest @ sun) > 0.98


def test_environment_files_load_and_bad_ones_are_refused(tmp_path):
    import cv2

    from pipeline.errors import LumistageError
    from pipeline.exr import write_exr
    from pipeline.maps.envmap import load_environment, procedural
    from pipeline.resources import resource_path

    env = procedural("studio", 64)
    write_exr(tmp_path / "studio.exr", env)
    np.testing.assert_allclose(load_environment(tmp_path / "studio.exr"), env, rtol=1e-6)
    cv2.imwrite(str(tmp_path / "studio.hdr"), np.ascontiguousarray(env[..., ::-1]))
    np.testing.assert_allclose(load_environment(tmp_path / "studio.hdr"), env, rtol=0.02, atol=1e-3)
    for name in ("studio", "sky"):  # the shipped ones
        assert load_environment(resource_path("envmaps", f"{name}.hdr")).shape == (128, 256, 3)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(LumistageError, match=r"\.exr or \.hdr"):
        load_environment(tmp_path / "notes.txt")
    with pytest.raises(LumistageError, match="not found"):
        load_environment(tmp_path / "none.hdr")


def test_surfaces_have_outward_frames_and_show_the_maps(gl, maps):
    from widgets.gl_renderer import OrbitCamera
    from widgets.surfaces import SURFACES, surface_mesh

    for kind in SURFACES:
        verts, tris = surface_mesh(kind, maps.extent_mm, 20.0)
        n, t = verts[:, 3:6], verts[:, 6:9]
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
        assert np.abs(np.sum(n * t, axis=1)).max() < 1e-4 or kind == "sphere"  # t ⟂ n (sphere: by build)
        assert tris.max() < len(verts)
        if kind != "sphere":
            assert n[:, 2].min() > 0.2, kind  # facing up: lit from above, seen from above
    gl.set_maps(maps)
    gl.set_light(PointLight((0.0, -80.0, 200.0)))
    cam = OrbitCamera(distance_mm=400.0, target=(0.0, 0.0, 40.0))
    images = {}
    for kind in SURFACES:
        gl.set_surface(kind, 20.0)
        images[kind] = gl.render_view_image((160, 120), cam, markers=False).astype(float)
    gl.set_surface("flat")
    background = images["flat"][:3, :3].mean()
    lit = {k: float((np.abs(img - background).sum(axis=2) > 30).mean()) for k, img in images.items()}
    assert lit["sphere"] > lit["flat"] and lit["cloth"] > lit["flat"] > 0  # the bigger surfaces fill more
    assert np.abs(images["sphere"] - images["cloth"]).mean() > 5
