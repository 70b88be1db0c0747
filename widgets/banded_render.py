"""One relit frame drawn a band of rows at a time, so the GUI thread runs between bands.

With software GL (Mesa's llvmpipe: lab PCs without a GPU driver, Qt's offscreen platform,
Xvfb) a whole frame of the sphere or the cloth under an environment takes 100-400 ms, and
moderngl holds the GIL through the draw and the read-back, so nothing else of the studio runs
meanwhile. Each band is the same draw clipped by the scissor (the vertex work repeats, the
fragment work, which is most of it, does not): the picture is the same pixel for pixel, and
the bands are sized from the last frame's cost to fit ``BAND_BUDGET_S`` each.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time

import numpy as np

from widgets.gl_renderer import OrbitCamera, RelightRenderer

BAND_BUDGET_S = 0.02  # one band's draw and read-back: well under the studio's 100 ms stall limit
MAX_BANDS = 32


MIN_BANDS = 4  # a frame may cost several times the last one (another surface, an environment)


def bands_for(frame_seconds: float | None, height: int) -> int:
    """How many bands a frame that took ``frame_seconds`` last time needs (None: unknown, 8)."""
    if frame_seconds is None:
        return min(8, max(1, height))
    return max(1, min(height, max(MIN_BANDS, min(MAX_BANDS, math.ceil(frame_seconds / BAND_BUDGET_S)))))


class BandedFrame:
    """A frame of ``renderer.render_view`` at ``size``, ``bands`` bands of rows; call ``step``
    until it returns True, then take ``image()``. The renderer's state (maps, lights, surface)
    must be the frame's before each step: a shared renderer may be used for other views between
    steps, so the caller sets it again (``prepare``)."""

    def __init__(self, renderer: RelightRenderer, size: tuple[int, int], camera: OrbitCamera,
                 exposure_stops: float, tone: str, bands: int, markers: bool = True) -> None:
        self.renderer = renderer
        self.size = size
        self.camera = dataclasses.replace(camera)  # the view as it was asked for
        self.exposure_stops, self.tone, self.markers = exposure_stops, tone, markers
        w, h = size
        edges = np.linspace(0, h, max(1, min(bands, h)) + 1).round().astype(int)
        self.rows = [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]
        self.done_bands = 0
        self.seconds = 0.0  # the draw time so far (the next frame's bands come from it)
        self._pixels = np.zeros((h, w, 3), np.uint8)  # bottom row first, as GL reads
        ctx = renderer.ctx
        with renderer._current():
            self._fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((w, h), 4)],
                                        depth_attachment=ctx.depth_renderbuffer((w, h)))

    @property
    def finished(self) -> bool:
        return self.done_bands >= len(self.rows)

    def step(self) -> bool:
        """Draw and read the next band; True when the frame is complete."""
        if self.finished:
            return True
        y0, y1 = self.rows[self.done_bands]
        w = self.size[0]
        t = time.perf_counter()
        with self.renderer._current():
            ctx = self.renderer.ctx
            self._fbo.scissor = (0, y0, w, y1 - y0)
            try:
                self.renderer.render_view(self._fbo, self.size, self.camera, self.exposure_stops,
                                          self.markers, tone=self.tone)
                band = self._fbo.read(viewport=(0, y0, w, y1 - y0), components=3, alignment=1)
            finally:
                self._fbo.scissor = None
                ctx.scissor = None
        self._pixels[y0:y1] = np.frombuffer(band, np.uint8).reshape(y1 - y0, w, 3)
        self.seconds += time.perf_counter() - t
        self.done_bands += 1
        if self.finished:
            self.release()
        return self.finished

    def run(self) -> np.ndarray:
        """Every remaining band at once (a caller that needs the picture now)."""
        while not self.step():
            pass
        return self.image()

    def image(self) -> np.ndarray:
        """(h, w, 3) uint8 sRGB, top row first."""
        return self._pixels[::-1].copy()

    def release(self) -> None:
        fbo, self._fbo = getattr(self, "_fbo", None), None
        if fbo is None:
            return
        with self.renderer._current():
            for att in (*fbo.color_attachments, fbo.depth_attachment):
                att.release()
            fbo.release()
