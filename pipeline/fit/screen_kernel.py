"""The compiled screening of a fitter chunk (numba): per point, in one pass over its
lumitexel or its geometry, what decides whether and on which entries it is fitted.

The torch expressions of the fitter (pipeline.fit.fitter._entry_weights and the dark and
few-LED tests) make a dozen (points x LEDs) temporaries; on kang2018 that was 7 % of a
chunk. These kernels keep NaN and infinity semantics (their finiteness tests must hold) and
divide exactly as torch does, so the grey mean is torch's to the bit.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.fit.kernels import NAN_SAFE_FASTMATH, njit

# out columns of grey_and_clipping
NONFINITE, CLIPPED = 0, 1


@njit(fastmath=NAN_SAFE_FASTMATH)
def grey_and_clipping(rgb, saturation, grey, out):  # pragma: no cover
    """For every point i of ``rgb`` (n, C, c): grey[i] = the channel mean, out[i, NONFINITE]
    = its NaN or infinite entries, out[i, CLIPPED] = its clipped LEDs: those whose brightest
    channel is at or above ``saturation``, or (``saturation`` < 0: none given) at the point's
    maximum when at least 3 LEDs are (a clipped highlight's plateau), else 0."""
    n, nc, c = rgb.shape
    count = grey.dtype.type(nc)
    peak = np.empty(c, rgb.dtype)
    for i in range(n):
        bad = 0
        for j in range(c):
            peak[j] = rgb[i, 0, j]
            grey[i, j] = rgb[i, 0, j]
        for ch in range(1, nc):
            for j in range(c):
                v = rgb[i, ch, j]
                peak[j] = max(peak[j], v)
                grey[i, j] += v
        for j in range(c):
            grey[i, j] /= count
            if not math.isfinite(grey[i, j]):
                bad += 1
        out[i, NONFINITE] = bad
        clipped = 0
        if saturation >= 0:
            for j in range(c):
                clipped += 1 if peak[j] >= saturation else 0
        else:
            top = peak[0]
            for j in range(1, c):
                top = max(top, peak[j])
            at_top = 0
            for j in range(c):
                at_top += 1 if peak[j] == top else 0
            clipped = at_top if top > 0 and at_top >= 3 else 0
        out[i, CLIPPED] = clipped


@njit
def lit_reference(led_factor, wi, wo, out):  # pragma: no cover
    """For every point i of a geometry: out[i, 0] = ‖led_factor · max(ωi_z, 0)‖ / π (what a
    flat diffuse point of unit albedo there returns, 0 with the view below the plane) and
    out[i, 1] = the LEDs that light it (led_factor > 0)."""
    n, c = led_factor.shape
    inv_pi = 1.0 / math.pi
    zero = led_factor.dtype.type(0)
    for i in range(n):
        acc = 0.0
        lit = 0.0
        for j in range(c):
            v = led_factor[i, j] * max(wi[i, 2, j], zero)
            acc += np.float64(v) * np.float64(v)
            lit += 1.0 if led_factor[i, j] > zero else 0.0
        out[i, 0] = math.sqrt(acc) * inv_pi if wo[i, 2] > 0 else 0.0
        out[i, 1] = lit
