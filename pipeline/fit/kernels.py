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

Each has a ``_projected`` variant for residuals of linear measurements W m (the
refinement against the photographs, pipeline.fit.refine): the per-LED terms are summed
into W's k rows on the fly.

Reductions over all LEDs are accumulated in float64 whatever the input precision (the
sums over one block of LEDs may be float32: _add_block, point_normal_equations), and the
lumitexel Gram entries are float64 products of the bases (evaluated in the geometry's
precision), so the cost of a float32 fit is still resolved at the noise-free optimum. Kernels release the GIL;
:func:`parallel_points` splits the points over threads. The formulas are those of
``model.evaluate`` line for line (its docstring derives them); tests hold the two equal.
numba needs no C compiler at run time (it ships LLVM), unlike torch.compile.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

try:  # the torch model is the fallback where numba is missing or fails to load
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this guards broken installs
    numba = None

# every module whose compiled code goes into a cached kernel (a kernel includes the helpers
# it calls from other modules)
KERNEL_MODULES = ("kernels.py", "lm_kernel.py", "colour_kernel.py", "confidence_kernel.py",
                  "screen_kernel.py")


def kernel_sources_hash(folder: Path | None = None) -> str | None:
    """sha256 (16 hex digits) of the kernel modules' sources, or None where they are not on
    disk (a frozen app without sources)."""
    folder = folder or Path(__file__).parent
    digest = hashlib.sha256()
    try:
        for name in KERNEL_MODULES:
            digest.update((folder / name).read_bytes())
    except OSError:
        return None
    return digest.hexdigest()[:16]


def kernel_cache_dir(base: str | Path | None = None) -> Path | None:
    """The folder of numba's cache for these kernels: one per version of their sources.

    numba re-checks only a cached function's own source file, so a kernel whose helper in
    another module changed (lm_kernel's LM calls kernels' Gram) would load the old compiled
    helper. Keyed by the hash of all kernel modules, a changed source gets a fresh folder.
    ``base``: numba's own NUMBA_CACHE_DIR where the user set one, else the user's cache."""
    key = kernel_sources_hash()
    if key is None:
        return None
    if not base:
        if os.name == "nt":
            base = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local") / "lumistage"
        else:
            base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lumistage"
    return Path(base) / f"numba-kernels-{key}"


if numba is not None:  # before the kernels below are declared: their cache locations are fixed then
    _cache = kernel_cache_dir(numba.config.CACHE_DIR)
    if _cache is not None:
        numba.config.CACHE_DIR = str(_cache)


# fast-math without the flags that assume no NaN or infinity (a kernel that tests for them
# must keep them) and without reciprocal division (x / 3 stays torch's x / 3)
NAN_SAFE_FASTMATH = frozenset({"nsz", "contract", "afn", "reassoc"})


def njit(fn: Callable[..., object] | None = None, *, inline: bool = False,
         fastmath: bool | frozenset[str] = True) -> Callable[..., object]:
    """Compile ``fn`` with numba when it is first called (GIL released); as is without numba.

    Compiled code is cached on disk (in :func:`kernel_cache_dir`), so only the first fit on
    a machine pays the ~20 s of compiling; where no cache location exists (a frozen app
    without sources) every process compiles.
    """
    if fn is None:  # used as @njit(inline=True)
        return lambda f: njit(f, inline=inline, fastmath=fastmath)
    if numba is None:  # pragma: no cover
        return fn
    # inline: per-LED helpers, merged into their callers' loops (a call per LED is 10x slower)
    options = {"nogil": True, "fastmath": set(fastmath) if isinstance(fastmath, frozenset) else fastmath,
               "error_model": "numpy",
               "inline": "always" if inline else "never"}
    try:
        return numba.njit(cache=True, **options)(fn)
    except RuntimeError:  # pragma: no cover - "no locator available": no cache, still compiled
        return numba.njit(cache=False, **options)(fn)

_EPS = 1e-12
_INV_PI = 1.0 / math.pi


def available() -> bool:
    """Whether the fused kernels can be used (numba imported and not disabled)."""
    return numba is not None and os.environ.get("LUMISTAGE_FIT_KERNELS", "1") != "0"


@njit(inline=True)
def _point_setup(i, wo, f, ax, ay):  # pragma: no cover
    """Per point: whether the view is above the surface, D's and G1(ωo)'s factor
    G1(ωo) / (4 cos θo π αx αy), and the ωo parts of ∂ln(spec)/∂(ω_t, ω_b, ω_n, ln αx, ln αy)."""
    ox = f[0, 0] * wo[i, 0] + f[0, 1] * wo[i, 1] + f[0, 2] * wo[i, 2]
    oy = f[1, 0] * wo[i, 0] + f[1, 1] * wo[i, 1] + f[1, 2] * wo[i, 2]
    oz = f[2, 0] * wo[i, 0] + f[2, 1] * wo[i, 1] + f[2, 2] * wo[i, 2]
    if oz <= 0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    ax2, ay2 = ax * ax, ay * ay
    woz2 = max(oz * oz, _EPS)
    a2o = (ax2 * ox * ox + ay2 * oy * oy) / woz2
    sqo = math.sqrt(1.0 + a2o)
    g1o = 2.0 / (1.0 + sqo)
    go = -1.0 / (sqo * (1.0 + sqo))  # 2 ∂ln G1/∂a² at ωo
    point = g1o / (4.0 * max(oz, _EPS) * math.pi * ax * ay)
    dpo_x = go * oy / oz * (ay2 + a2o) + oy / oz
    dpo_y = -go * ox / oz * (ax2 + a2o) - ox / oz
    dpo_z = go * ox * oy * (ax2 - ay2) / woz2
    dpo_ax = go * ax2 * ox * ox / woz2 - 1.0
    dpo_ay = go * ay2 * oy * oy / woz2 - 1.0
    return True, point, dpo_x, dpo_y, dpo_z, dpo_ax, dpo_ay


@njit(inline=True)
def _frame9(f):  # pragma: no cover
    return f[0, 0], f[0, 1], f[0, 2], f[1, 0], f[1, 1], f[1, 2], f[2, 0], f[2, 1], f[2, 2]


@njit(inline=True)
def _cast9(f9, dt):  # pragma: no cover
    return (dt(f9[0]), dt(f9[1]), dt(f9[2]), dt(f9[3]), dt(f9[4]), dt(f9[5]), dt(f9[6]), dt(f9[7]),
            dt(f9[8]))


# LEDs per block of the two-pass kernels below: a first, branch-free pass puts the per-LED
# terms of a block into small buffers (vectorised over LEDs), a second one reduces them; the
# buffers (7 x 256 float64, 14 KB) stay in the L1 cache
LED_BLOCK = 256


@njit(inline=True)
def _model_block(i, j0, j1, wi, h, led_factor, spec_factor, f9, ax2, ay2, point, md, ms
                 ):  # pragma: no cover
    """Md, Ms of point i under LEDs j0 <= j < j1 into md[j - j0], ms[j - j0] (model.evaluate's
    formulas; f9 = the frame's rows t, b, n as 9 scalars), without branches: an LED below the
    point's horizon gets 0 by a mask, so that the loop vectorises. Computed in the dtype of
    md and ms (float64, or float32 for the projected kernels: twice the lanes, see _add_block)."""
    dt = md.dtype.type
    t0, t1, t2, b0, b1, b2, n0, n1, n2 = _cast9(f9, dt)
    ax2_, ay2_, point_ = dt(ax2), dt(ay2), dt(point)
    inv_ax2, inv_ay2 = dt(1.0) / ax2_, dt(1.0) / ay2_
    one, two, zero, eps, inv_pi = dt(1.0), dt(2.0), dt(0.0), dt(1e-6), dt(_INV_PI)
    for j in range(j0, j1):
        x0, x1, x2 = dt(wi[i, 0, j]), dt(wi[i, 1, j]), dt(wi[i, 2, j])
        g0, g1, g2 = dt(h[i, 0, j]), dt(h[i, 1, j]), dt(h[i, 2, j])
        wz = n0 * x0 + n1 * x1 + n2 * x2
        lit = one if wz > zero else zero
        wx = t0 * x0 + t1 * x1 + t2 * x2
        wy = b0 * x0 + b1 * x1 + b2 * x2
        hx = t0 * g0 + t1 * g1 + t2 * g2
        hy = b0 * g0 + b1 * g1 + b2 * g2
        hz = n0 * g0 + n1 * g1 + n2 * g2
        s = hx * hx * inv_ax2 + hy * hy * inv_ay2 + hz * hz
        wzc = max(wz, eps)
        a2i = (ax2_ * wx * wx + ay2_ * wy * wy) / (wzc * wzc)
        g1i = two / (one + math.sqrt(one + a2i))
        md[j - j0] = lit * dt(led_factor[i, j]) * wz * inv_pi
        ms[j - j0] = lit * dt(spec_factor[i, j]) * g1i / (s * s) * point_


@njit(inline=True)
def _jacobian_block(i, j0, j1, wi, h, led_factor, spec_factor, f9, ax2, ay2, rd, rs, point, dpo, e
                    ):  # pragma: no cover
    """e[0..4, j - j0] = ∂(ρd Md + ρs Ms)/∂(ω_t, ω_b, ω_n, ln αx, ln αy), e[5] = Md, e[6] = Ms
    for LEDs j0 <= j < j1 (model.evaluate's formulas; ∂/∂ρd, ∂/∂ρs are Md, Ms; dpo: _point_setup's
    ωo parts), without branches as _model_block, in the dtype of e."""
    dt = e.dtype.type
    t0, t1, t2, b0, b1, b2, n0, n1, n2 = _cast9(f9, dt)
    dpo_x, dpo_y, dpo_z, dpo_ax, dpo_ay = dt(dpo[0]), dt(dpo[1]), dt(dpo[2]), dt(dpo[3]), dt(dpo[4])
    ax2_, ay2_, rd_, rs_, point_ = dt(ax2), dt(ay2), dt(rd), dt(rs), dt(point)
    one, zero, eps, inv_pi = dt(1.0), dt(0.0), dt(1e-6), dt(_INV_PI)
    inv_ax2, inv_ay2 = one / ax2_, one / ay2_
    for j in range(j0, j1):
        x0, x1, x2 = dt(wi[i, 0, j]), dt(wi[i, 1, j]), dt(wi[i, 2, j])
        g0, g1, g2 = dt(h[i, 0, j]), dt(h[i, 1, j]), dt(h[i, 2, j])
        wz = n0 * x0 + n1 * x1 + n2 * x2
        lit = one if wz > zero else zero
        wx = t0 * x0 + t1 * x1 + t2 * x2
        wy = b0 * x0 + b1 * x1 + b2 * x2
        hx = t0 * g0 + t1 * g1 + t2 * g2
        hy = b0 * g0 + b1 * g1 + b2 * g2
        hz = n0 * g0 + n1 * g1 + n2 * g2
        lf = lit * dt(led_factor[i, j])
        inv_s = one / (hx * hx * inv_ax2 + hy * hy * inv_ay2 + hz * hz)
        wzc = max(wz, eps)
        inv_wz2 = one / (wzc * wzc)
        a2i = (ax2_ * wx * wx + ay2_ * wy * wy) * inv_wz2
        sqi = math.sqrt(one + a2i)
        ms = lit * dt(spec_factor[i, j]) * dt(2.0) / (one + sqi) * (inv_s * inv_s) * point_
        u = dt(4.0) * inv_s
        gi = -one / (sqi * (one + sqi))
        gw = gi / wzc
        giw = gi * inv_wz2
        spec = ms * rs_
        diff = lf * rd_ * inv_pi
        k = j - j0
        e[0, k] = spec * (u * hy * hz * (one - inv_ay2) + gw * wy * (ay2_ + a2i) + dpo_x) - diff * wy
        e[1, k] = spec * (u * hx * hz * (inv_ax2 - one) - gw * wx * (ax2_ + a2i) + dpo_y) + diff * wx
        e[2, k] = spec * (u * hx * hy * (inv_ay2 - inv_ax2) + gi * wx * wy * (ax2_ - ay2_) * inv_wz2 + dpo_z)
        e[3, k] = spec * (u * hx * hx * inv_ax2 + giw * ax2_ * wx * wx + dpo_ax)
        e[4, k] = spec * (u * hy * hy * inv_ay2 + giw * ay2_ * wy * wy + dpo_ay)
        e[5, k] = lf * wz * inv_pi
        e[6, k] = ms


@njit(inline=True)
def _project2(md, ms, m, j0, pt, pd, ps):  # pragma: no cover
    """pd += Wᵀ-weighted Md, ps += Ms over a block: pd[q] += Σ_t pt[j0 + t, q] md[t] (t < m),
    four LEDs per update of the accumulators (2x fewer loads and stores than one at a time).
    The products and sums are in the dtype of md, ms, pt and pd (the block's partial sums:
    float32 with the kernels' float32 Wᵀ, see _add_block)."""
    k = pt.shape[1]
    t = 0
    while t + 4 <= m:
        j = j0 + t
        a0, a1, a2, a3 = md[t], md[t + 1], md[t + 2], md[t + 3]
        b0, b1, b2, b3 = ms[t], ms[t + 1], ms[t + 2], ms[t + 3]
        for q in range(k):
            w0, w1, w2, w3 = pt[j, q], pt[j + 1, q], pt[j + 2, q], pt[j + 3, q]
            pd[q] += w0 * a0 + w1 * a1 + w2 * a2 + w3 * a3
            ps[q] += w0 * b0 + w1 * b1 + w2 * b2 + w3 * b3
        t += 4
    while t < m:
        for q in range(k):
            pd[q] += pt[j0 + t, q] * md[t]
            ps[q] += pt[j0 + t, q] * ms[t]
        t += 1


@njit(inline=True)
def _project7(e, m, j0, pt, pj):  # pragma: no cover
    """pj[a, q] += Σ_t pt[j0 + t, q] e[a, t] for the seven rows of a block (t < m), four LEDs
    per update of the accumulators; in the dtype of e, pt and pj (as _project2)."""
    k = pt.shape[1]
    t = 0
    while t + 4 <= m:
        j = j0 + t
        a0, a1, a2, a3 = e[0, t], e[0, t + 1], e[0, t + 2], e[0, t + 3]
        b0, b1, b2, b3 = e[1, t], e[1, t + 1], e[1, t + 2], e[1, t + 3]
        c0, c1, c2, c3 = e[2, t], e[2, t + 1], e[2, t + 2], e[2, t + 3]
        d0, d1, d2, d3 = e[3, t], e[3, t + 1], e[3, t + 2], e[3, t + 3]
        f0, f1, f2, f3 = e[4, t], e[4, t + 1], e[4, t + 2], e[4, t + 3]
        g0, g1, g2, g3 = e[5, t], e[5, t + 1], e[5, t + 2], e[5, t + 3]
        h0, h1, h2, h3 = e[6, t], e[6, t + 1], e[6, t + 2], e[6, t + 3]
        for q in range(k):
            w0, w1, w2, w3 = pt[j, q], pt[j + 1, q], pt[j + 2, q], pt[j + 3, q]
            pj[0, q] += w0 * a0 + w1 * a1 + w2 * a2 + w3 * a3
            pj[1, q] += w0 * b0 + w1 * b1 + w2 * b2 + w3 * b3
            pj[2, q] += w0 * c0 + w1 * c1 + w2 * c2 + w3 * c3
            pj[3, q] += w0 * d0 + w1 * d1 + w2 * d2 + w3 * d3
            pj[4, q] += w0 * f0 + w1 * f1 + w2 * f2 + w3 * f3
            pj[5, q] += w0 * g0 + w1 * g1 + w2 * g2 + w3 * g3
            pj[6, q] += w0 * h0 + w1 * h1 + w2 * h2 + w3 * h3
        t += 4
    while t < m:
        for q in range(k):
            w = pt[j0 + t, q]
            for a in range(7):
                pj[a, q] += w * e[a, t]
        t += 1


@njit(inline=True)
def _add_block(part, total):  # pragma: no cover
    """total += part (rows x k) and part = 0: a block's partial sums of the projection, in W's
    precision (float32: half the bytes of Wᵀ to stream and twice the lanes per multiply-add),
    into the float64 totals that the Gram entries and normal equations are formed from. A
    block's sum runs over at most LED_BLOCK LEDs, so its rounding stays near float32's 6e-8
    relative to the block's terms."""
    for a in range(part.shape[0]):
        for q in range(part.shape[1]):
            total[a, q] += np.float64(part[a, q])
            part[a, q] = 0


@njit
def point_gram(i, wi, h, wo, led_factor, spec_factor, y, f, ax, ay, out):  # pragma: no cover
    """out = (Md·Md, Md·Ms, Ms·Ms, Md·y, Ms·y, y·y) of point i at frame f (3, 3) (float64).

    Md and Ms are evaluated in the geometry's precision (float32 for a reconstruction: twice
    the lanes, 1.3-1.5x for this kernel), their products and sums in float64: the Gram
    entries are then exact for those bases, so the cost formed from them has no cancellation
    beyond the bases' own rounding (relative 6e-8 per LED)."""
    visible, point = _point_setup(i, wo, f, ax, ay)[:2]
    f9, ax2, ay2 = _frame9(f), ax * ax, ay * ay
    c = wi.shape[2]
    md, ms = np.empty(LED_BLOCK, wi.dtype), np.empty(LED_BLOCK, wi.dtype)
    saa = sab = sbb = say = sby = syy = 0.0
    for j0 in range(0, c, LED_BLOCK):
        j1 = min(c, j0 + LED_BLOCK)
        for j in range(j0, j1):
            yj = np.float64(y[i, j])
            syy += yj * yj
        if not visible:
            continue
        _model_block(i, j0, j1, wi, h, led_factor, spec_factor, f9, ax2, ay2, point, md, ms)
        for k in range(j1 - j0):
            a, b, yj = np.float64(md[k]), np.float64(ms[k]), np.float64(y[i, j0 + k])
            saa += a * a
            sab += a * b
            sbb += b * b
            say += a * yj
            sby += b * yj
    out[0], out[1], out[2], out[3], out[4], out[5] = saa, sab, sbb, say, sby, syy


@njit
def point_gram_projected(i, wi, h, wo, led_factor, spec_factor, y, pt, f, ax, ay, out):  # pragma: no cover
    """point_gram of the measurements W m: bases W Md, W Ms with pt = Wᵀ (c, k), y (N, k).
    Each LED block is projected in pt's precision (_add_block), the totals are float64."""
    k = pt.shape[1]
    tot = np.zeros((2, k))
    part = np.zeros((2, k), pt.dtype)
    visible, point = _point_setup(i, wo, f, ax, ay)[:2]
    f9, ax2, ay2 = _frame9(f), ax * ax, ay * ay
    c = wi.shape[2]
    md, ms = np.empty(LED_BLOCK, pt.dtype), np.empty(LED_BLOCK, pt.dtype)
    if visible:
        for j0 in range(0, c, LED_BLOCK):
            j1 = min(c, j0 + LED_BLOCK)
            _model_block(i, j0, j1, wi, h, led_factor, spec_factor, f9, ax2, ay2, point, md, ms)
            _project2(md, ms, j1 - j0, j0, pt, part[0], part[1])
            _add_block(part, tot)
    saa = sab = sbb = say = sby = syy = 0.0
    for q in range(k):
        yq = np.float64(y[i, q])
        pd, ps = tot[0, q], tot[1, q]
        saa += pd * pd
        sab += pd * ps
        sbb += ps * ps
        say += pd * yq
        sby += ps * yq
        syy += yq * yq
    out[0], out[1], out[2], out[3], out[4], out[5] = saa, sab, sbb, say, sby, syy


@njit
def gram_of(i, wi, h, wo, led_factor, spec_factor, y, pt, f, ax, ay, out):  # pragma: no cover
    """point_gram, or with pt = Wᵀ of shape (c, k) point_gram_projected; pt of shape (0, 0)
    means no projection."""
    if pt.shape[0] > 0:
        point_gram_projected(i, wi, h, wo, led_factor, spec_factor, y, pt, f, ax, ay, out)
    else:
        point_gram(i, wi, h, wo, led_factor, spec_factor, y, f, ax, ay, out)


@njit
def trial_gram_kernel(idx, wi, h, wo, led_factor, spec_factor, frame, ax, ay, y, pt, out):  # pragma: no cover
    """out[k] = gram_of point idx[k] at frame[k], ax[k], ay[k]."""
    for k in range(idx.shape[0]):
        gram_of(idx[k], wi, h, wo, led_factor, spec_factor, y, pt, frame[k], ax[k], ay[k], out[k])


@njit
def point_normal_equations(i, wi, h, wo, led_factor, spec_factor, y, f, ax, ay, rd, rs, jtj, g
                           ):  # pragma: no cover
    """jtj = JᵀJ (7, 7), g = Jᵀr (7) of point i over (ω_t, ω_b, ω_n, ln αx, ln αy, ρd, ρs)."""
    visible, point, dx, dy, dz, dax, day = _point_setup(i, wo, f, ax, ay)
    f9, ax2, ay2, dpo = _frame9(f), ax * ax, ay * ay, (dx, dy, dz, dax, day)
    for a in range(7):
        g[a] = 0.0
        for b in range(7):
            jtj[a, b] = 0.0
    if not visible:
        return
    c = wi.shape[2]
    # the block's terms and its 35 dot products in the geometry's precision (float32 for a
    # reconstruction: twice the lanes), each block's sums added to the float64 totals; only
    # the step direction depends on them, the cost that accepts a step is float64 (point_gram)
    e = np.empty((7, LED_BLOCK), wi.dtype)
    r = np.empty(LED_BLOCK, wi.dtype)
    zero = wi.dtype.type(0.0)
    for j0 in range(0, c, LED_BLOCK):
        j1 = min(c, j0 + LED_BLOCK)
        m = j1 - j0
        _jacobian_block(i, j0, j1, wi, h, led_factor, spec_factor, f9, ax2, ay2, rd, rs, point, dpo, e)
        for t in range(m):
            r[t] = rd * np.float64(e[5, t]) + rs * np.float64(e[6, t]) - np.float64(y[i, j0 + t])
        # 28 + 7 dot products over the block, each a vectorised reduction
        for a in range(7):
            acc = zero
            for t in range(m):
                acc += e[a, t] * r[t]
            g[a] += np.float64(acc)
            for b in range(a, 7):
                acc = zero
                for t in range(m):
                    acc += e[a, t] * e[b, t]
                jtj[a, b] += np.float64(acc)
    for a in range(7):
        for b in range(a + 1, 7):
            jtj[b, a] = jtj[a, b]


@njit
def point_normal_equations_projected(i, wi, h, wo, led_factor, spec_factor, y, pt, f, ax, ay, rd, rs,
                                     jtj, g):  # pragma: no cover
    """point_normal_equations of the measurements W m (pt = Wᵀ (c, k), y (N, k)): J = W ∂m.
    The model's W m is ρd (W Md) + ρs (W Ms), two of the seven projected rows. Blocks are
    projected in pt's precision (_add_block); JᵀJ and Jᵀr are formed in float64."""
    k = pt.shape[1]
    pj = np.zeros((7, k))
    part = np.zeros((7, k), pt.dtype)
    visible, point, dx, dy, dz, dax, day = _point_setup(i, wo, f, ax, ay)
    f9, ax2, ay2, dpo = _frame9(f), ax * ax, ay * ay, (dx, dy, dz, dax, day)
    c = wi.shape[2]
    e = np.empty((7, LED_BLOCK), pt.dtype)  # the block's terms, computed in W's precision
    if visible:
        for j0 in range(0, c, LED_BLOCK):
            j1 = min(c, j0 + LED_BLOCK)
            _jacobian_block(i, j0, j1, wi, h, led_factor, spec_factor, f9, ax2, ay2, rd, rs, point, dpo, e)
            _project7(e, j1 - j0, j0, pt, part)
            _add_block(part, pj)
    for a in range(7):
        acc = 0.0
        for q in range(k):
            acc += pj[a, q] * (rd * pj[5, q] + rs * pj[6, q] - np.float64(y[i, q]))
        g[a] = acc
        for b in range(a, 7):
            acc = 0.0
            for q in range(k):
                acc += pj[a, q] * pj[b, q]
            jtj[a, b] = acc
            jtj[b, a] = acc


@njit
def normal_equations_of(i, wi, h, wo, led_factor, spec_factor, y, pt, f, ax, ay, rd, rs, jtj, g
                        ):  # pragma: no cover
    """point_normal_equations, or point_normal_equations_projected (as gram_of)."""
    if pt.shape[0] > 0:
        point_normal_equations_projected(i, wi, h, wo, led_factor, spec_factor, y, pt, f, ax, ay, rd, rs,
                                         jtj, g)
    else:
        point_normal_equations(i, wi, h, wo, led_factor, spec_factor, y, f, ax, ay, rd, rs, jtj, g)


@njit
def point_geometry_kernel(positions, led_pos_t, led_normal_t, power, table, camera, weight, f0,
                          wi, h, wo, led_factor, fresnel, spec_factor):  # pragma: no cover
    """model.point_geometry for points ``positions`` (n, 3); LED positions and normals as rows
    x, y, z (3, c); ``table`` (c, K) or (0, 0), ``weight`` (n, c) or (0, 0) for none. Writes wi, h
    (n, 3, c), wo (n, 3) and the three (n, c) factors, computed in their dtype.

    Each block of LEDs is computed into a small buffer (a vectorised loop), then written out
    one output row at a time: storing the nine output streams in the same loop ran 2x
    slower on this project's machines than the whole computation does."""
    c = led_pos_t.shape[1]
    k_max = table.shape[1] - 1
    dt = wi.dtype.type
    one, zero, eps, f0_ = dt(1.0), dt(0.0), dt(_EPS), dt(f0)
    buf = np.empty((9, LED_BLOCK), wi.dtype)
    for i in range(positions.shape[0]):
        px, py, pz = dt(positions[i, 0]), dt(positions[i, 1]), dt(positions[i, 2])
        vx, vy, vz = dt(camera[0]) - px, dt(camera[1]) - py, dt(camera[2]) - pz
        inv_v = one / np.sqrt(vx * vx + vy * vy + vz * vz)
        ox, oy, oz = vx * inv_v, vy * inv_v, vz * inv_v
        wo[i, 0], wo[i, 1], wo[i, 2] = ox, oy, oz
        for j0 in range(0, c, LED_BLOCK):
            j1 = min(c, j0 + LED_BLOCK)
            m = j1 - j0
            for j in range(j0, j1):
                dx, dy, dz = dt(led_pos_t[0, j]) - px, dt(led_pos_t[1, j]) - py, dt(led_pos_t[2, j]) - pz
                r2 = dx * dx + dy * dy + dz * dz
                inv_r = one / np.sqrt(r2)
                lx, ly, lz = dx * inv_r, dy * inv_r, dz * inv_r
                hx, hy, hz = lx + ox, ly + oy, lz + oz
                inv_h = one / max(np.sqrt(hx * hx + hy * hy + hz * hz), eps)
                hx, hy, hz = hx * inv_h, hy * inv_h, hz * inv_h
                nx, ny, nz = dt(led_normal_t[0, j]), dt(led_normal_t[1, j]), dt(led_normal_t[2, j])
                cos_l = -(lx * nx + ly * ny + lz * nz)
                t = j - j0
                buf[0, t], buf[1, t], buf[2, t] = lx, ly, lz
                buf[3, t], buf[4, t], buf[5, t] = hx, hy, hz
                buf[6, t] = dt(power[j]) * max(cos_l, zero) / r2
                ch = min(max(lx * hx + ly * hy + lz * hz, zero), one)
                q = one - ch
                buf[7, t] = f0_ + (one - f0_) * (q * q) * (q * q) * q
                buf[8, t] = cos_l  # for the profile below
            if k_max >= 0:  # the LEDs' emission profile, interpolated in cos θ_l
                for t in range(m):
                    x = min(max(buf[8, t], zero), one) * dt(k_max)
                    i0 = min(int(x), k_max - 1)  # x >= 0: truncation is floor
                    w = x - dt(i0)
                    v0 = dt(table[j0 + t, i0])
                    buf[6, t] *= v0 + w * (dt(table[j0 + t, i0 + 1]) - v0)
            if weight.shape[0] > 0:
                for t in range(m):
                    buf[6, t] *= dt(weight[i, j0 + t])
            for a in range(3):
                for t in range(m):
                    wi[i, a, j0 + t] = buf[a, t]
                for t in range(m):
                    h[i, a, j0 + t] = buf[3 + a, t]
            for t in range(m):
                led_factor[i, j0 + t] = buf[6, t]
            for t in range(m):
                fresnel[i, j0 + t] = buf[7, t]
            for t in range(m):
                spec_factor[i, j0 + t] = buf[6, t] * buf[7, t]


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
