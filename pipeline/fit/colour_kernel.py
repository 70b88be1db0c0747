"""The compiled colour pass (numba): per point at its fitted frame and roughness, the Gram
entries that give every channel's exact-NNLS albedos and residual, in one pass over the LEDs.

What the torch model does with (points x LEDs) arrays of Md and Ms (fitter.colour_albedo and
the flags' lobe test), here LED by LED in registers with float64 sums. In its own module so
that its numba cache is apart from the LM kernels'.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.fit.kernels import LED_BLOCK, _frame9, _model_block, _point_setup, _project2, njit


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
    c = wi.shape[2]
    projected = pt.shape[0] > 0
    pd, ps = np.zeros(kk), np.zeros(kk)
    md, ms = np.empty(LED_BLOCK), np.empty(LED_BLOCK)
    for k in range(idx.shape[0]):
        i = idx[k]
        f = frames[k]
        ax, ay = alphas[k, 0], alphas[k, 1]
        visible, point = _point_setup(i, wo, f, ax, ay)[:2]
        f9, ax2, ay2 = _frame9(f), ax * ax, ay * ay
        o = out[k]
        for q in range(o.shape[0]):
            o[q] = 0.0
        if projected:
            pd[:] = 0.0
            ps[:] = 0.0
        for j0 in range(0, c, LED_BLOCK):
            if not visible:
                break
            j1 = min(c, j0 + LED_BLOCK)
            m = j1 - j0
            _model_block(i, j0, j1, wi, h, led_factor, spec_factor, f9, ax2, ay2, point, md, ms)
            if projected:
                _project2(md, ms, m, j0, pt, pd, ps)
                continue
            saa = sab = sbb = 0.0
            for t in range(m):
                saa += md[t] * md[t]
                sab += md[t] * ms[t]
                sbb += ms[t] * ms[t]
            o[0] += saa
            o[1] += sab
            o[2] += sbb
            for ch in range(nc):
                sp = sq = 0.0
                for t in range(m):
                    v = np.float64(y[i, ch, j0 + t])
                    sp += md[t] * v
                    sq += ms[t] * v
                o[3 + 3 * ch] += sp
                o[4 + 3 * ch] += sq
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
            t0, t1, t2, b0, b1, b2, n0, n1, n2 = f9
            smin = math.inf
            for j in range(c):
                x0, x1, x2 = np.float64(wi[i, 0, j]), np.float64(wi[i, 1, j]), np.float64(wi[i, 2, j])
                g0, g1, g2 = np.float64(h[i, 0, j]), np.float64(h[i, 1, j]), np.float64(h[i, 2, j])
                wz = n0 * x0 + n1 * x1 + n2 * x2
                hz = n0 * g0 + n1 * g1 + n2 * g2
                hx = t0 * g0 + t1 * g1 + t2 * g2
                hy = b0 * g0 + b1 * g1 + b2 * g2
                v = hx * hx / ax2 + hy * hy / ay2 + hz * hz
                # & and a select, not `and`'s branches: the loop vectorises (half the pass's time)
                seen = (led_factor[i, j] > 0) & (wz > 0) & (hz > 0)
                smin = min(smin, v if seen else math.inf)
            s_min[k] = smin
