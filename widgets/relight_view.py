"""RelightView: the Preview viewport, an SVBRDF on the sample plane relit in real time.

A QOpenGLWidget whose moderngl context comes from Qt's; the shading is
widgets.gl_renderer (same GLSL as the headless tests, same BRDF as pipeline.maps.render).
On Qt's offscreen platform (no GL for widgets) ``make_relight_view`` gives ``RelightImageView``,
which renders the same frames through a standalone EGL context and paints them as images.
The display transform (exposure, filmic or linear tone curve, sRGB) is pipeline.maps.tonemap's.
Mouse: left-drag moves the light in its horizontal plane, right-drag (or Shift+left)
orbits the view, the wheel zooms; Ctrl+wheel raises or lowers the light.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from PySide6.QtCore import QPointF, Qt, QTimer, Signal
from PySide6.QtGui import QColor, QGuiApplication, QImage, QMouseEvent, QPainter, QPaintEvent, QWheelEvent
from PySide6.QtOpenGLWidgets import QOpenGLWidget
from PySide6.QtWidgets import QWidget

from pipeline.maps.render import DiskLight, Light, PointLight
from pipeline.maps.svbrdf import SvbrdfMaps
from widgets.gl_renderer import OrbitCamera, RelightRenderer, standalone, tone_id

_ORBIT_DEG_PER_PIXEL = 0.4
_MIN_ELEVATION, _MAX_ELEVATION = 5.0, 89.0


class _RelightControls:
    """What both viewports share: maps, light, view, exposure and tone, and the mouse.

    The concrete classes are a QOpenGLWidget (Qt's GL context) and, where Qt has no GL (its
    offscreen platform: self-tests, screenshots on a headless machine), a plain widget that
    renders through a standalone EGL context into an image. Both declare the signals.
    """

    def _init_relight(self) -> None:
        self.setMinimumSize(240, 180)
        self.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        self.setToolTip("Left-drag: move the light · Right-drag or Shift+drag: orbit · Wheel: zoom · "
                        "Ctrl+wheel: light height")
        self._ctx = None
        self._renderer: RelightRenderer | None = None
        self._maps: SvbrdfMaps | None = None
        self._maps_dirty = False
        self._light: Light = PointLight((40.0, -40.0, 150.0))
        self._camera = OrbitCamera()
        self._exposure = 0.0
        self._tone = "filmic"
        self._environment = None  # pipeline.maps.envmap.EnvironmentLights or None
        self._light_enabled = True
        self._surface = ("flat", None)  # widgets.surfaces kind, tile size in mm (None: the sample's)
        self.setAcceptDrops(True)  # an .exr or .hdr dropped here becomes the environment
        self._drag: tuple[Qt.MouseButton, QPointF] | None = None
        self._drag_moves_light = False

    # ---- public API --------------------------------------------------------------------
    def set_maps(self, maps: SvbrdfMaps) -> None:
        maps.validate()
        self._maps, self._maps_dirty = maps, True
        x0, y0, x1, y1 = maps.extent_mm
        span = max(x1 - x0, y1 - y0)
        self._camera.distance_mm = max(self._camera.distance_mm, 0.5 * span / math.tan(
            math.radians(self._camera.fov_y_deg / 2)) * 1.3)
        self.update()

    def maps(self) -> SvbrdfMaps | None:
        return self._maps

    def clear_maps(self) -> None:
        """Show nothing (the maps were closed); the light and view stay."""
        self._maps, self._maps_dirty = None, False
        self.update()

    def set_point_light(self, position: tuple[float, float, float], power: float | None = None) -> None:
        self._set_light(PointLight(tuple(float(v) for v in position), power))  # type: ignore[arg-type]

    def set_disk_light(self, center: tuple[float, float, float], radius: float, power: float | None = None,
                       normal: tuple[float, float, float] | None = None) -> None:
        self._set_light(DiskLight(tuple(float(v) for v in center), float(radius), power, normal))  # type: ignore[arg-type]

    def set_light(self, light: Light) -> None:
        self._set_light(light)

    def light(self) -> Light:
        return self._light

    def set_view(self, position: tuple[float, float, float]) -> None:
        """Look at the sample centre from ``position`` (mm)."""
        fov = self._camera.fov_y_deg
        self._camera = OrbitCamera.from_position(position, fov)
        self._view_changed()

    def set_orbit(self, azimuth_deg: float, elevation_deg: float, distance_mm: float | None = None) -> None:
        self._camera.azimuth_deg = float(azimuth_deg)
        self._camera.elevation_deg = float(np.clip(elevation_deg, _MIN_ELEVATION, _MAX_ELEVATION))
        if distance_mm is not None:
            self._camera.distance_mm = max(1.0, float(distance_mm))
        self._view_changed()

    def orbit(self, d_azimuth_deg: float, d_elevation_deg: float) -> None:
        self.set_orbit(self._camera.azimuth_deg + d_azimuth_deg, self._camera.elevation_deg + d_elevation_deg)

    def camera(self) -> OrbitCamera:
        return dataclasses.replace(self._camera)

    def view_position(self) -> tuple[float, float, float]:
        e = self._camera.eye()
        return float(e[0]), float(e[1]), float(e[2])

    def set_exposure(self, stops: float) -> None:
        self._exposure = float(stops)
        self.update()

    def exposure(self) -> float:
        return self._exposure

    def set_tone(self, tone: str) -> None:
        """``filmic`` or ``linear`` (pipeline.maps.tonemap), the same curve the other tabs use."""
        tone_id(tone)  # a bad name raises here
        self._tone = tone
        self.update()

    def tone(self) -> str:
        return self._tone

    def set_environment(self, lights) -> None:
        """Image-based lighting (``pipeline.maps.envmap.EnvironmentLights``) added to the light, or None."""
        self._environment = lights
        self.update()

    def environment(self):
        return self._environment

    def set_surface(self, kind: str, tile_mm: float | None = None) -> None:
        """Show the maps on ``flat`` (the sample), a ``sphere`` or ``cloth``, tiled every ``tile_mm``."""
        from widgets.surfaces import SURFACES

        if kind not in SURFACES:
            raise ValueError(f"unknown surface {kind!r}: one of {', '.join(SURFACES)}")
        from widgets.surfaces import CENTRE_MM, SPAN_MM

        self._surface = (kind, tile_mm)
        self._camera.target = (0.0, 0.0, CENTRE_MM[kind])  # orbit around the surface's middle
        if kind in SPAN_MM:  # the whole surface in view
            self._camera.distance_mm = max(self._camera.distance_mm, 0.5 * SPAN_MM[kind] / math.tan(
                math.radians(self._camera.fov_y_deg / 2)) * 1.6)
        self._view_changed()

    def surface(self) -> tuple[str, float | None]:
        return self._surface

    def set_light_enabled(self, on: bool) -> None:
        """Off: only the environment lights the maps (and no light marker is drawn)."""
        self._light_enabled = bool(on)
        self.update()

    # an environment map dropped on the viewport: the panel loads it (``environment_dropped``)
    def dragEnterEvent(self, event) -> None:
        if any(u.toLocalFile().lower().endswith((".exr", ".hdr")) for u in event.mimeData().urls()):
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:
        for url in event.mimeData().urls():
            path = url.toLocalFile()
            if path.lower().endswith((".exr", ".hdr")):
                self.environment_dropped.emit(path)
                event.acceptProposedAction()
                return

    # ---- internals -----------------------------------------------------------------------
    def _set_light(self, light: Light) -> None:
        light.points()  # validates: a bad light raises here, not in paintGL
        self._light = light
        pos = light.position if isinstance(light, PointLight) else light.center
        self.update()
        self.light_moved.emit(float(pos[0]), float(pos[1]), float(pos[2]))

    def _view_changed(self) -> None:
        self.update()
        self.view_changed.emit(*self.view_position())

    def _move_light_to(self, pos: tuple[float, float, float]) -> None:
        if isinstance(self._light, PointLight):
            self._set_light(dataclasses.replace(self._light, position=pos))
        else:
            self._set_light(dataclasses.replace(self._light, center=pos))

    def _light_position(self) -> tuple[float, float, float]:
        return self._light.position if isinstance(self._light, PointLight) else self._light.center

    def mousePressEvent(self, event: QMouseEvent) -> None:
        button = event.button()
        shift = bool(event.modifiers() & Qt.KeyboardModifier.ShiftModifier)
        self._drag_moves_light = button == Qt.MouseButton.LeftButton and not shift
        self._drag = (button, event.position())
        if self._drag_moves_light:
            self._drag_light(event.position())
        event.accept()

    def mouseMoveEvent(self, event: QMouseEvent) -> None:
        if self._drag is None:
            return
        if self._drag_moves_light:
            self._drag_light(event.position())
        else:
            delta = event.position() - self._drag[1]
            self._drag = (self._drag[0], event.position())
            self.orbit(-delta.x() * _ORBIT_DEG_PER_PIXEL, delta.y() * _ORBIT_DEG_PER_PIXEL)
        event.accept()

    def mouseReleaseEvent(self, event: QMouseEvent) -> None:
        self._drag = None
        event.accept()

    def wheelEvent(self, event: QWheelEvent) -> None:
        steps = event.angleDelta().y() / 120.0
        if event.modifiers() & Qt.KeyboardModifier.ControlModifier:
            x, y, z = self._light_position()
            self._move_light_to((x, y, max(1.0, z * 1.1**steps)))
        else:
            self._camera.distance_mm = max(10.0, self._camera.distance_mm / 1.1**steps)
            self._view_changed()
        event.accept()

    def _drag_light(self, pos: QPointF) -> None:
        """Put the light above the point of the sample plane under the mouse, at its height."""
        w, h = max(1, self.width()), max(1, self.height())
        ndc_x = 2.0 * pos.x() / w - 1.0
        ndc_y = 1.0 - 2.0 * pos.y() / h
        origin, direction = self._camera.ray(ndc_x, ndc_y, w / h)
        z = self._light_position()[2]
        if abs(direction[2]) < 1e-9:
            return
        s = -origin[2] / direction[2]
        if s <= 0:
            return
        hit = origin + s * direction
        self._move_light_to((float(hit[0]), float(hit[1]), z))


class RelightView(_RelightControls, QOpenGLWidget):
    """Relit sample plane in Qt's GL context. Positions in mm, exposure in stops, light power in
    lumitexel units."""

    light_moved = Signal(float, float, float)  # new light position (or disk centre), mm
    view_changed = Signal(float, float, float)  # new view (eye) position, mm
    gl_error = Signal(str)  # the GL context or shaders failed; the message says why
    environment_dropped = Signal(str)  # an .exr/.hdr file dropped on the viewport

    def __init__(self, parent=None) -> None:
        QOpenGLWidget.__init__(self, parent)
        self._init_relight()

    def grab_image(self) -> QImage:
        """The current frame (renders if needed)."""
        return self.grabFramebuffer()

    # ---- Qt overrides ----------------------------------------------------------------------
    def initializeGL(self) -> None:
        import moderngl

        try:
            self._ctx = moderngl.create_context()
            self._renderer = RelightRenderer(self._ctx)
        except Exception as exc:  # no usable GL: say so instead of crashing the window
            self._renderer = None
            self.gl_error.emit(f"the relight viewport needs OpenGL 3.3: {exc}")
            return
        self._maps_dirty = self._maps is not None
        ctx = self.context()
        if ctx is not None:
            ctx.aboutToBeDestroyed.connect(self._release_gl)

    def _release_gl(self) -> None:
        if self._renderer is not None:
            self.makeCurrent()
            self._renderer.release()
            self.doneCurrent()
            self._renderer = None

    def paintGL(self) -> None:
        if self._ctx is None:
            return
        fbo = self._ctx.detect_framebuffer(self.defaultFramebufferObject())
        ratio = self.devicePixelRatioF()
        size = (max(1, round(self.width() * ratio)), max(1, round(self.height() * ratio)))
        if self._renderer is None or self._maps is None:
            fbo.use()
            fbo.clear(0.12, 0.12, 0.13, 1.0)
            return
        if self._maps_dirty:
            self._renderer.set_maps(self._maps)
            self._maps_dirty = False
        self._renderer.set_light(self._light)
        self._renderer.set_environment(self._environment)
        self._renderer.light_enabled = self._light_enabled
        if (self._renderer.surface, self._renderer.tile_mm) != self._surface:
            self._renderer.set_surface(*self._surface)
        self._renderer.render_view(fbo, size, self._camera, self._exposure, tone=self._tone)


_HEADLESS: tuple | None = None  # (context, renderer) shared by every image viewport


def headless_renderer() -> RelightRenderer:
    global _HEADLESS
    if _HEADLESS is None:
        _HEADLESS = standalone()
    return _HEADLESS[1]


def _uniform_maps(h: int, w: int) -> SvbrdfMaps:
    """An h x w grey, slightly glossy flat sample 20 mm wide (the warm-up's frames)."""
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1.0
    tangent = np.zeros((h, w, 3), np.float32)
    tangent[..., 0] = 1.0
    grey = np.full((h, w, 3), 0.3, np.float32)
    rough = np.full((h, w), 0.2, np.float32)
    return SvbrdfMaps(normal, tangent, rough, rough, grey, grey, (-10.0, -10.0, 10.0, 10.0))


def warm_up(renderer: RelightRenderer) -> None:
    """Draw each kind of frame the studio draws once, tiny, so the GL driver compiles its shader
    variants now (behind the splash), not at the first frame the user asks for.

    Software GL (Mesa's llvmpipe) compiles a variant per sampler and pipeline state at its first
    draw, not at link time: the first flat, tiled (repeating textures) and banded (scissored)
    frames each cost 200-450 ms of the GUI thread with an empty shader cache. Uniforms (lights,
    the environment's lights, tone curve) need no new variant."""
    from pipeline.maps.envmap import EnvironmentLights
    from widgets.banded_render import BandedFrame

    environment = EnvironmentLights(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 1.0, 1.0]]))
    camera = OrbitCamera.from_position((0.0, -200.0, 200.0))
    before = (renderer.surface, renderer.tile_mm)
    renderer.set_environment(environment)
    # llvmpipe keys its samplers on whether width and height are powers of two: maps come in all
    for shape in ((4, 4), (6, 6), (4, 6), (6, 4)):
        renderer.set_maps(_uniform_maps(*shape))
        for surface in ("flat", "sphere"):  # clamped and repeating textures
            renderer.set_surface(surface)
            for tone in ("filmic", "linear"):
                BandedFrame(renderer, (8, 8), camera, 0.0, tone, bands=2).run()
                renderer.render_view_image((8, 8), camera, tone=tone)
        renderer.render_texel_space((0.0, 0.0, 300.0), 0.0, "filmic")
        renderer.render_texel_space((0.0, 0.0, 300.0))
    renderer.set_environment(None)
    renderer.set_surface(*before)


class RelightImageView(_RelightControls, QWidget):
    """The same viewport without Qt's GL: each frame is rendered by ``RelightRenderer`` in a
    standalone (EGL) context into an image and painted, so Qt's offscreen platform shows it too.

    Software GL takes up to a few hundred ms a frame, so a new frame is drawn a band at a time
    (widgets.banded_render), one band per turn of the event loop, and the last complete frame
    stays on screen until the new one is whole: the GUI never waits for the viewport."""

    light_moved = Signal(float, float, float)
    view_changed = Signal(float, float, float)
    gl_error = Signal(str)
    environment_dropped = Signal(str)
    frame_ready = Signal()

    def __init__(self, parent=None) -> None:
        QWidget.__init__(self, parent)
        self._init_relight()
        self._frame: QImage | None = None
        self._frame_key: tuple | None = None
        self._pending = None  # the BandedFrame being drawn
        self._pending_key: tuple | None = None
        self._frame_seconds: float | None = None  # the last whole frame's draw time
        self._failed = ""
        self._band_timer = QTimer(self)
        self._band_timer.setSingleShot(True)
        self._band_timer.setInterval(0)
        self._band_timer.timeout.connect(self._draw_band)

    def _frame_size(self) -> tuple[int, int]:
        ratio = self.devicePixelRatioF()
        return max(1, round(self.width() * ratio)), max(1, round(self.height() * ratio))

    def _key(self) -> tuple:
        return (self._frame_size(), id(self._maps), self._light, dataclasses.astuple(self._camera),
                self._exposure, self._tone, id(self._environment), self._light_enabled, self._surface)

    def _prepared_renderer(self) -> RelightRenderer:
        """The shared headless renderer set to this view's state (other views may use it too)."""
        renderer = headless_renderer()
        if renderer.maps is not self._maps:
            renderer.set_maps(self._maps)
        renderer.set_light(self._light)
        renderer.set_environment(self._environment)
        renderer.light_enabled = self._light_enabled
        if (renderer.surface, renderer.tile_mm) != self._surface:
            renderer.set_surface(*self._surface)
        return renderer

    def _gl_failed(self, exc: Exception) -> None:
        if not self._failed:  # no EGL either: say so once, paint the message
            self._failed = f"the relight viewport needs OpenGL 3.3 (EGL here): {exc}"
            self.gl_error.emit(self._failed)
        self._drop_pending()

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self._pending.release()
        self._pending, self._pending_key = None, None
        self._band_timer.stop()

    def _start_frame(self, key: tuple) -> None:
        from widgets.banded_render import BandedFrame, bands_for

        self._drop_pending()
        size = self._frame_size()
        last = self._frame_key
        # another surface or environment costs another time: the last frame's says nothing
        known = last is not None and (last[6], last[8]) == (key[6], key[8])
        bands = bands_for(self._frame_seconds if known else None, size[1])
        try:
            self._pending = BandedFrame(self._prepared_renderer(), size, self._camera, self._exposure,
                                        self._tone, bands)
        except Exception as exc:
            self._gl_failed(exc)
            return
        self._pending_key = key
        self._band_timer.start()

    def _draw_band(self) -> None:
        frame = self._pending
        if frame is None:
            return
        if self._key() != self._pending_key:  # the view changed meanwhile: draw the new one
            self._start_frame(self._key())
            return
        try:
            self._prepared_renderer()
            done = frame.step()
        except Exception as exc:
            self._gl_failed(exc)
            return
        if not done:
            self._band_timer.start()
            return
        self._show(frame.image(), self._pending_key, frame.seconds)
        self._pending, self._pending_key = None, None
        self.update()
        self.frame_ready.emit()

    def _show(self, rgb: np.ndarray, key: tuple, seconds: float) -> None:
        from widgets._qimage import rgb_to_qimage

        self._frame, self._frame_key, self._frame_seconds = rgb_to_qimage(rgb), key, seconds
        self._frame.setDevicePixelRatio(self.devicePixelRatioF())

    def is_frame_current(self) -> bool:
        """The picture on screen is the view as it is now (no frame still being drawn)."""
        return self._maps is None or bool(self._failed) or self._frame_key == self._key()

    def grab_image(self) -> QImage:
        """The current view's frame, drawn now if it is not on screen yet."""
        if self._maps is None:
            return self.grab().toImage()
        key = self._key()
        if self._frame_key != key:
            from widgets.banded_render import BandedFrame

            self._drop_pending()
            try:
                frame = BandedFrame(self._prepared_renderer(), self._frame_size(), self._camera,
                                    self._exposure, self._tone, 1)
                self._show(frame.run(), key, frame.seconds)
            except Exception as exc:
                self._gl_failed(exc)
                return self.grab().toImage()
        return self._frame  # type: ignore[return-value]

    def paintEvent(self, _event: QPaintEvent) -> None:
        if self._maps is not None and not self._failed:
            key = self._key()
            if key != self._frame_key and key != self._pending_key:
                self._start_frame(key)
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(31, 31, 33))
        if self._maps is not None and self._frame is not None and not self._failed:
            # the last whole frame, stretched to the widget while a resized one is drawn
            p.drawImage(self.rect(), self._frame)
        elif self._failed:
            p.setPen(QColor(220, 220, 220))
            p.drawText(self.rect().adjusted(8, 8, -8, -8),
                       int(Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap), self._failed)
        p.end()


SOFTWARE_GL = ("llvmpipe", "softpipe", "software rasterizer", "swrast", "swr")


def software_gl() -> bool:
    """The machine's GL renders on the CPU (Mesa's llvmpipe and kin: no GPU driver, Xvfb)."""
    try:
        renderer = headless_renderer()
    except Exception:
        return False
    return is_software_renderer(str(renderer.ctx.info.get("GL_RENDERER", "")))


def is_software_renderer(gl_renderer: str) -> bool:
    """``GL_RENDERER`` names a CPU rasterizer."""
    name = gl_renderer.lower()
    return any(s in name for s in SOFTWARE_GL)


def make_relight_view(parent=None) -> RelightView | RelightImageView:
    """The GL widget where Qt has OpenGL on a GPU; the image-rendering one on Qt's offscreen
    platform, and where GL renders on the CPU: a QOpenGLWidget draws its whole frame in the GUI
    thread (100-400 ms on llvmpipe), the image view a band at a time (the same picture)."""
    if QGuiApplication.platformName() == "offscreen" or software_gl():
        return RelightImageView(parent)
    return RelightView(parent)
