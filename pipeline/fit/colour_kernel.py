"""The compiled colour pass (numba): per point at its fitted frame and roughness, the Gram
entries that give every channel's exact-NNLS albedos and residual, in one pass over the LEDs.

What the torch model does with (points x LEDs) arrays of Md and Ms (fitter.colour_albedo and
the flags' lobe test), here LED by LED in registers with float64 sums. In its own module so
that its numba cache is apart from the LM kernels'.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.fit.kernels import _frame9, _led_model, _point_setup, njit


@njit
def colour_points(idx, wi, h, wo, led_factor, spec_factor, y, pt, frames, alphas, out, s_min
                  ):  # pragma: no cover
    """For points idx[k] at frames[k] (3, 3) and alphas[k] = (αx, αy): out[k] = (Md·Md, Md·Ms,
    Ms·Ms, then per channel C of y (N, C, c) Md·y_C, Ms·y_C, y_C·y_C). With pt = Wᵀ (c, k) the
    bases are seen through W and y is (N, C, k). s_min (n,) or (0,): the smallest
    s = (h_x/αx)² + (h_y/αy)² + h_z² over the LEDs that light the point and see the lobe's side
    (h_z > 0): above 2 no LED sees the lobe above a quarter of its peak."""
    nc = y.shape[1]
    kk = pt.shape[1]
    projected = pt.shape[0] > 0
    pd, ps = np.zeros(kk), np.zeros(kk)
    for k in range(idx.shape[0]):
        i = idx[k]
        f = frames[k]
        ax, ay = alphas[k, 0], alphas[k, 1]
        visible, point = _point_setup(i, wo, f, ax, ay)[:2]
        f9, ax2, ay2 = _frame9(f), ax * ax, ay * ay
        t0, t1, t2, b0, b1, b2, n0, n1, n2 = f9
        o = out[k]
        for q in range(o.shape[0]):
            o[q] = 0.0
        if projected:
            pd[:] = 0.0
            ps[:] = 0.0
        smin = math.inf
        for j in range(wi.shape[2]):
            if s_min.shape[0] > 0:
                wz = n0 * wi[i, 0, j] + n1 * wi[i, 1, j] + n2 * wi[i, 2, j]
                hz = n0 * h[i, 0, j] + n1 * h[i, 1, j] + n2 * h[i, 2, j]
                if led_factor[i, j] > 0 and wz > 0 and hz > 0:
                    hx = t0 * h[i, 0, j] + t1 * h[i, 1, j] + t2 * h[i, 2, j]
                    hy = b0 * h[i, 0, j] + b1 * h[i, 1, j] + b2 * h[i, 2, j]
                    smin = min(smin, hx * hx / ax2 + hy * hy / ay2 + hz * hz)
            if not visible:
                continue
            md, ms = _led_model(i, j, wi, h, led_factor, spec_factor, f9, ax2, ay2, point)
            if md == 0.0 and ms == 0.0:
                continue
            if projected:
                for q in range(kk):
                    pd[q] += pt[j, q] * md
                    ps[q] += pt[j, q] * ms
            else:
                o[0] += md * md
                o[1] += md * ms
                o[2] += ms * ms
                for ch in range(nc):
                    v = np.float64(y[i, ch, j])
                    o[3 + 3 * ch] += md * v
                    o[4 + 3 * ch] += ms * v
        if projected:
            for q in range(kk):
                o[0] += pd[q] * pd[q]
                o[1] += pd[q] * ps[q]
                o[2] += ps[q] * ps[q]
                for ch in range(nc):
                    v = np.float64(y[i, ch, q])
                    o[3 + 3 * ch] += pd[q] * v
                    o[4 + 3 * ch] += ps[q] * v
        # y·y in float64 products: the residual is the small difference of these sums
        for ch in range(nc):
            acc = 0.0
            for j in range(y.shape[2]):
                v = np.float64(y[i, ch, j])
                acc += v * v
            o[5 + 3 * ch] = acc
        if s_min.shape[0] > 0:
            s_min[k] = smin
