"""Fused CPU kernels for the fitter's hot operations (numba, compiled when first used).

The torch model (:mod:`pipeline.fit.model`) builds every per-LED quantity as its own
(points x LEDs) array: a Jacobian pass is ~80 memory-bound array operations and a
7-row Jacobian that is only ever reduced to JᵀJ and Jᵀr. These kernels compute exactly
the same model, LED by LED in registers, and return only the per-point reductions:

- :func:`point_gram` (over many points: :func:`trial_gram_kernel`): for a trial frame and
  roughness, the inner products of the diffuse and specular bases with each other and
  with the target (what the exact two-variable NNLS of the albedos needs), no bases
  stored.
- :func:`point_normal_equations`: JᵀJ (7 x 7) and Jᵀr (7) at the current parameters
  (called per point by the compiled LM loop, :mod:`pipeline.fit.lm_kernel`).
- :func:`point_geometry_kernel`: ``model.point_geometry`` in one pass.

Reductions are accumulated in float64 whatever the input precision, so the cost of a
float32 fit is still resolved at the noise-free optimum. Kernels release the GIL;
:func:`parallel_points` splits the points over threads. The formulas are those of
``model.evaluate`` line for line (its docstring derives them); tests hold the two equal.
numba needs no C compiler at run time (it ships LLVM), unlike torch.compile.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

try:  # the torch model is the fallback where numba is missing or fails to load
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this guards broken installs
    numba = None


def njit(fn: Callable[..., object]) -> Callable[..., object]:
    """Compile ``fn`` with numba when it is first called (GIL released); as is without numba.

    Compiled code is cached on disk (numba's cache, next to the source or in the user's
    cache folder), so only the first fit on a machine pays the ~20 s of compiling; where
    no cache location exists (a frozen app without sources) every process compiles.
    """
    if numba is None:  # pragma: no cover
        return fn
    options = {"nogil": True, "fastmath": True, "error_model": "numpy"}
    try:
        return numba.njit(cache=True, **options)(fn)
    except RuntimeError:  # pragma: no cover - "no locator available": no cache, still compiled
        return numba.njit(cache=False, **options)(fn)

_EPS = 1e-12
_INV_PI = 1.0 / math.pi


def available() -> bool:
    """Whether the fused kernels can be used (numba imported and not disabled)."""
    return numba is not None and os.environ.get("LUMISTAGE_FIT_KERNELS", "1") != "0"


@njit
def point_gram(i, wi, h, wo, led_factor, spec_factor, y, f, ax, ay, out):  # pragma: no cover
    """out = (Md·Md, Md·Ms, Ms·Ms, Md·y, Ms·y, y·y) of point i at frame f (3, 3) (float64)."""
    c = wi.shape[2]
    t0, t1, t2 = f[0, 0], f[0, 1], f[0, 2]
    b0, b1, b2 = f[1, 0], f[1, 1], f[1, 2]
    n0, n1, n2 = f[2, 0], f[2, 1], f[2, 2]
    ox = t0 * wo[i, 0] + t1 * wo[i, 1] + t2 * wo[i, 2]
    oy = b0 * wo[i, 0] + b1 * wo[i, 1] + b2 * wo[i, 2]
    oz = n0 * wo[i, 0] + n1 * wo[i, 1] + n2 * wo[i, 2]
    ax2, ay2 = ax * ax, ay * ay
    inv_ax2, inv_ay2 = 1.0 / ax2, 1.0 / ay2
    saa = sab = sbb = say = sby = syy = 0.0
    if oz > 0:
        woz2 = max(oz * oz, _EPS)
        a2o = (ax2 * ox * ox + ay2 * oy * oy) / woz2
        g1o = 2.0 / (1.0 + math.sqrt(1.0 + a2o))
        point = g1o / (4.0 * max(oz, _EPS) * math.pi * ax * ay)
        for j in range(c):
            wz = n0 * wi[i, 0, j] + n1 * wi[i, 1, j] + n2 * wi[i, 2, j]
            yj = y[i, j]
            md = 0.0
            ms = 0.0
            if wz > 0:
                wx = t0 * wi[i, 0, j] + t1 * wi[i, 1, j] + t2 * wi[i, 2, j]
                wy = b0 * wi[i, 0, j] + b1 * wi[i, 1, j] + b2 * wi[i, 2, j]
                hx = t0 * h[i, 0, j] + t1 * h[i, 1, j] + t2 * h[i, 2, j]
                hy = b0 * h[i, 0, j] + b1 * h[i, 1, j] + b2 * h[i, 2, j]
                hz = n0 * h[i, 0, j] + n1 * h[i, 1, j] + n2 * h[i, 2, j]
                md = led_factor[i, j] * wz * _INV_PI
                s = hx * hx * inv_ax2 + hy * hy * inv_ay2 + hz * hz
                wzc = max(wz, 1e-6)
                a2i = (ax2 * wx * wx + ay2 * wy * wy) / (wzc * wzc)
                g1i = 2.0 / (1.0 + math.sqrt(1.0 + a2i))
                ms = spec_factor[i, j] * g1i / (s * s) * point
            saa += md * md
            sab += md * ms
            sbb += ms * ms
            say += md * yj
            sby += ms * yj
            syy += yj * yj
    else:
        for j in range(c):
            syy += y[i, j] * y[i, j]
    out[0], out[1], out[2], out[3], out[4], out[5] = saa, sab, sbb, say, sby, syy


@njit
def trial_gram_kernel(idx, wi, h, wo, led_factor, spec_factor, frame, ax, ay, y, out):  # pragma: no cover
    """out[k] = point_gram of point idx[k] at frame[k], ax[k], ay[k]."""
    for k in range(idx.shape[0]):
        point_gram(idx[k], wi, h, wo, led_factor, spec_factor, y, frame[k], ax[k], ay[k], out[k])


@njit
def point_normal_equations(i, wi, h, wo, led_factor, spec_factor, y, f, axk, ayk, rd, rs, jtj, g
                           ):  # pragma: no cover
    """jtj = JᵀJ (7, 7), g = Jᵀr (7) of point i over (ω_t, ω_b, ω_n, ln αx, ln αy, ρd, ρs)."""
    c = wi.shape[2]
    acc = np.zeros(35)
    jr = np.zeros(7)
    t0, t1, t2 = f[0, 0], f[0, 1], f[0, 2]
    b0, b1, b2 = f[1, 0], f[1, 1], f[1, 2]
    n0, n1, n2 = f[2, 0], f[2, 1], f[2, 2]
    ox = t0 * wo[i, 0] + t1 * wo[i, 1] + t2 * wo[i, 2]
    oy = b0 * wo[i, 0] + b1 * wo[i, 1] + b2 * wo[i, 2]
    oz = n0 * wo[i, 0] + n1 * wo[i, 1] + n2 * wo[i, 2]
    if oz > 0:
        ax2, ay2 = axk * axk, ayk * ayk
        inv_ax2, inv_ay2 = 1.0 / ax2, 1.0 / ay2
        woz2 = max(oz * oz, _EPS)
        a2o = (ax2 * ox * ox + ay2 * oy * oy) / woz2
        sqo = math.sqrt(1.0 + a2o)
        g1o = 2.0 / (1.0 + sqo)
        go = -1.0 / (sqo * (1.0 + sqo))  # 2 ∂ln G1/∂a² at ωo
        point = g1o / (4.0 * max(oz, _EPS) * math.pi * axk * ayk)
        # per-point parts of ∂ln(spec)/∂(ω, ln α) from G1(ωo) / cos θo
        dpo_x = go * oy / oz * (ay2 + a2o) + oy / oz
        dpo_y = -go * ox / oz * (ax2 + a2o) - ox / oz
        dpo_z = go * ox * oy * (ax2 - ay2) / woz2
        dpo_ax = go * ax2 * ox * ox / woz2 - 1.0
        dpo_ay = go * ay2 * oy * oy / woz2 - 1.0
        s00 = s01 = s02 = s03 = s04 = s05 = s06 = 0.0
        s11 = s12 = s13 = s14 = s15 = s16 = 0.0
        s22 = s23 = s24 = s25 = s26 = 0.0
        s33 = s34 = s35 = s36 = 0.0
        s44 = s45 = s46 = 0.0
        s55 = s56 = 0.0
        s66 = 0.0
        r0 = r1 = r2 = r3 = r4 = r5 = r6 = 0.0
        for j in range(c):
            wz = n0 * wi[i, 0, j] + n1 * wi[i, 1, j] + n2 * wi[i, 2, j]
            res = -y[i, j]
            j0 = j1 = j2 = j3 = j4 = j5 = j6 = 0.0
            if wz > 0:
                wx = t0 * wi[i, 0, j] + t1 * wi[i, 1, j] + t2 * wi[i, 2, j]
                wy = b0 * wi[i, 0, j] + b1 * wi[i, 1, j] + b2 * wi[i, 2, j]
                hx = t0 * h[i, 0, j] + t1 * h[i, 1, j] + t2 * h[i, 2, j]
                hy = b0 * h[i, 0, j] + b1 * h[i, 1, j] + b2 * h[i, 2, j]
                hz = n0 * h[i, 0, j] + n1 * h[i, 1, j] + n2 * h[i, 2, j]
                lf = led_factor[i, j]
                md = lf * wz * _INV_PI
                s = hx * hx * inv_ax2 + hy * hy * inv_ay2 + hz * hz
                inv_s = 1.0 / s
                wzc = max(wz, 1e-6)
                inv_wz2 = 1.0 / (wzc * wzc)
                a2i = (ax2 * wx * wx + ay2 * wy * wy) * inv_wz2
                sqi = math.sqrt(1.0 + a2i)
                g1i = 2.0 / (1.0 + sqi)
                ms = spec_factor[i, j] * g1i * (inv_s * inv_s) * point
                res += rd * md + rs * ms
                u = 4.0 * inv_s
                gi = -1.0 / (sqi * (1.0 + sqi))
                gw = gi / wzc
                spec = ms * rs
                diff = lf * rd * _INV_PI
                j0 = spec * (u * hy * hz * (1.0 - inv_ay2) + gw * wy * (ay2 + a2i) + dpo_x) - diff * wy
                j1 = spec * (u * hx * hz * (inv_ax2 - 1.0) - gw * wx * (ax2 + a2i) + dpo_y) + diff * wx
                j2 = spec * (u * hx * hy * (inv_ay2 - inv_ax2) + gi * wx * wy * (ax2 - ay2) * inv_wz2
                             + dpo_z)
                giw = gi * inv_wz2
                j3 = spec * (u * hx * hx * inv_ax2 + giw * ax2 * wx * wx + dpo_ax)
                j4 = spec * (u * hy * hy * inv_ay2 + giw * ay2 * wy * wy + dpo_ay)
                j5 = md
                j6 = ms
            s00 += j0 * j0
            s01 += j0 * j1
            s02 += j0 * j2
            s03 += j0 * j3
            s04 += j0 * j4
            s05 += j0 * j5
            s06 += j0 * j6
            s11 += j1 * j1
            s12 += j1 * j2
            s13 += j1 * j3
            s14 += j1 * j4
            s15 += j1 * j5
            s16 += j1 * j6
            s22 += j2 * j2
            s23 += j2 * j3
            s24 += j2 * j4
            s25 += j2 * j5
            s26 += j2 * j6
            s33 += j3 * j3
            s34 += j3 * j4
            s35 += j3 * j5
            s36 += j3 * j6
            s44 += j4 * j4
            s45 += j4 * j5
            s46 += j4 * j6
            s55 += j5 * j5
            s56 += j5 * j6
            s66 += j6 * j6
            r0 += j0 * res
            r1 += j1 * res
            r2 += j2 * res
            r3 += j3 * res
            r4 += j4 * res
            r5 += j5 * res
            r6 += j6 * res
        acc[0], acc[1], acc[2], acc[3], acc[4], acc[5], acc[6] = s00, s01, s02, s03, s04, s05, s06
        acc[7], acc[8], acc[9], acc[10], acc[11], acc[12] = s11, s12, s13, s14, s15, s16
        acc[13], acc[14], acc[15], acc[16], acc[17] = s22, s23, s24, s25, s26
        acc[18], acc[19], acc[20], acc[21] = s33, s34, s35, s36
        acc[22], acc[23], acc[24] = s44, s45, s46
        acc[25], acc[26] = s55, s56
        acc[27] = s66
        jr[0], jr[1], jr[2], jr[3], jr[4], jr[5], jr[6] = r0, r1, r2, r3, r4, r5, r6
    q = 0
    for a in range(7):
        for b in range(a, 7):
            jtj[a, b] = acc[q]
            jtj[b, a] = acc[q]
            q += 1
        g[a] = jr[a]


@njit
def point_geometry_kernel(positions, led_pos, led_normal, power, table, camera, weight, f0,
                    wi, h, wo, led_factor, fresnel, spec_factor):  # pragma: no cover
    """model.point_geometry for points ``positions`` (n, 3); ``table`` (c, K) or (0, 0), ``weight``
    (n, c) or (0, 0) for none. Writes wi, h (n, 3, c), wo (n, 3) and the three (n, c) factors."""
    c = led_pos.shape[0]
    k_max = table.shape[1] - 1
    for i in range(positions.shape[0]):
        px, py, pz = positions[i, 0], positions[i, 1], positions[i, 2]
        vx, vy, vz = camera[0] - px, camera[1] - py, camera[2] - pz
        inv_v = 1.0 / math.sqrt(vx * vx + vy * vy + vz * vz)
        ox, oy, oz = vx * inv_v, vy * inv_v, vz * inv_v
        wo[i, 0], wo[i, 1], wo[i, 2] = ox, oy, oz
        for j in range(c):
            dx, dy, dz = led_pos[j, 0] - px, led_pos[j, 1] - py, led_pos[j, 2] - pz
            r2 = dx * dx + dy * dy + dz * dz
            inv_r = 1.0 / math.sqrt(r2)
            lx, ly, lz = dx * inv_r, dy * inv_r, dz * inv_r
            hx, hy, hz = lx + ox, ly + oy, lz + oz
            inv_h = 1.0 / max(math.sqrt(hx * hx + hy * hy + hz * hz), _EPS)
            hx, hy, hz = hx * inv_h, hy * inv_h, hz * inv_h
            cos_l = -(lx * led_normal[j, 0] + ly * led_normal[j, 1] + lz * led_normal[j, 2])
            factor = power[j] * max(cos_l, 0.0) / r2
            if k_max >= 0:
                x = min(max(cos_l, 0.0), 1.0) * k_max
                i0 = min(int(x), k_max - 1)  # x >= 0: truncation is floor
                w = x - i0
                v0 = table[j, i0]
                factor *= v0 + w * (table[j, i0 + 1] - v0)
            if weight.shape[0] > 0:
                factor *= weight[i, j]
            ch = min(max(lx * hx + ly * hy + lz * hz, 0.0), 1.0)
            m = 1.0 - ch
            fr = f0 + (1.0 - f0) * (m * m) * (m * m) * m
            wi[i, 0, j], wi[i, 1, j], wi[i, 2, j] = lx, ly, lz
            h[i, 0, j], h[i, 1, j], h[i, 2, j] = hx, hy, hz
            led_factor[i, j] = factor
            fresnel[i, j] = fr
            spec_factor[i, j] = factor * fr


_POOL: ThreadPoolExecutor | None = None
MIN_POINTS_PER_THREAD = 8  # below this a thread costs more than it saves


def parallel_points(run: Callable[[slice], None], n: int, threads: int, balance: bool = False) -> None:
    """Call ``run(slice)`` over [0, n) in contiguous parts on ``threads`` threads.

    ``balance``: four parts per thread, handed out as threads free up (for work whose cost
    varies from point to point, like LM iterations); otherwise one part per thread.
    """
    per_thread = 4 if balance else 1
    parts = max(1, min(threads * per_thread, n // MIN_POINTS_PER_THREAD))
    if parts == 1 or threads <= 1:
        run(slice(0, n))
        return
    global _POOL
    if _POOL is None or _POOL._max_workers < threads:  # grow the shared pool
        _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="lumistage-fit")
    cuts = np.linspace(0, n, parts + 1).astype(int)
    futures = [_POOL.submit(run, slice(int(a), int(b))) for a, b in itertools.pairwise(cuts)]
    for f in futures:
        f.result()
