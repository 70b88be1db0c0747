"""Levenberg–Marquardt for one point at a time, compiled (numba): the CPU path of lm.py.

Every point is its own 7-parameter problem, so on the CPU the whole iteration loop can
run per point in compiled code: no per-iteration array bookkeeping, and each point stops
after exactly the iterations it needs (the batched torch loop pays for its slowest point
in every chunk). The step is the one :func:`pipeline.fit.lm.levenberg_marquardt` takes,
rule for rule: damped normal equations, roughness on a bound held, rotation and ln α
step limits, Rodrigues update of the frame, exact NNLS albedos of the trial, acceptance
on the true cost, λ/3 or λ·4, the same convergence tests. tests/test_fit_kernels.py
holds the two loops to the same answers.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.fit.kernels import gram_of, njit, normal_equations_of

# indices into the settings vector handed to the kernel
LO, HI, NZ_MIN, MAX_IT, FTOL, XTOL, LAM0, LAM_MAX, MAX_ROT, MAX_LA, EXACT, TINY, ISO = range(13)
NUM_SETTINGS = 13


@njit
def nnls2(a, b, c, p, q):  # pragma: no cover
    """Scalar pipeline.fit.nnls.nnls2: x1, x2 >= 0 minimising the two-variable quadratic."""
    tiny = 2.2250738585072014e-308
    det = a * c - b * b
    scale = max(a * c, tiny)
    if det > 1e-7 * scale:
        u1 = (c * p - b * q) / det
        u2 = (a * q - b * p) / det
        if u1 >= 0 and u2 >= 0:
            return u1, u2
    x1 = max(p / max(a, tiny), 0.0) if a > tiny else 0.0
    x2 = max(q / max(c, tiny), 0.0) if c > tiny else 0.0
    if x1 * p >= x2 * q:
        return x1, 0.0
    return 0.0, x2


@njit
def solve_small(a, rhs, out):  # pragma: no cover
    """out = a⁻¹ rhs for a small matrix by Gaussian elimination with partial pivoting."""
    n = rhs.shape[0]
    m = a.copy()
    x = rhs.copy()
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(m[r, col]) > abs(m[piv, col]):
                piv = r
        if piv != col:
            for cc in range(n):
                m[col, cc], m[piv, cc] = m[piv, cc], m[col, cc]
            x[col], x[piv] = x[piv], x[col]
        d = m[col, col]
        if d == 0.0:
            d = 1e-300
        for r in range(col + 1, n):
            f = m[r, col] / d
            if f != 0.0:
                for cc in range(col, n):
                    m[r, cc] -= f * m[col, cc]
                x[r] -= f * x[col]
    for r in range(n - 1, -1, -1):
        acc = x[r]
        for cc in range(r + 1, n):
            acc -= m[r, cc] * out[cc]
        d = m[r, r] if m[r, r] != 0.0 else 1e-300
        out[r] = acc / d


@njit
def tie_isotropic(a, rhs):  # pragma: no cover
    """The damped system ``a δ = rhs`` (7 x 7) for an isotropic lobe, in place: ln αy follows
    ln αx (their rows and columns summed into αx's, αy's then held; set δ[4] = δ[3] after
    the solve) and the rotation about the normal, which an isotropic lobe cannot see, is held."""
    for c in range(7):
        a[3, c] += a[4, c]
    for r in range(7):
        a[r, 3] += a[r, 4]
    rhs[3] += rhs[4]
    for held in (2, 4):
        for c in range(7):
            a[held, c] = 0.0
            a[c, held] = 0.0
        a[held, held] = 1.0
        rhs[held] = 0.0


@njit
def rotate_frame(f, wx, wy, wz, out):  # pragma: no cover
    """model.rotate_frames for one frame: turned by ω in its own axes, re-orthonormalised."""
    theta2 = wx * wx + wy * wy + wz * wz
    if theta2 < 1e-8:
        a = 1.0 - theta2 / 6.0
        b = 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta2
    # Q = I + a K + b K², K = [ω]x; the new rows are (Qᵀ F)
    kk = ((0.0, -wz, wy), (wz, 0.0, -wx), (-wy, wx, 0.0))
    new = np.empty((3, 3))
    for r in range(3):
        for cc in range(3):
            acc = 0.0
            for m in range(3):
                # Q[m, r] = δ + a K[m, r] + b (K²)[m, r], (K²)[m, r] = Σ_l K[m, l] K[l, r]
                k2 = kk[m][0] * kk[0][r] + kk[m][1] * kk[1][r] + kk[m][2] * kk[2][r]
                qmr = (1.0 if m == r else 0.0) + a * kk[m][r] + b * k2
                acc += qmr * f[m, cc]
            new[r, cc] = acc
    nn = math.sqrt(new[2, 0] ** 2 + new[2, 1] ** 2 + new[2, 2] ** 2)
    n0, n1, n2 = new[2, 0] / nn, new[2, 1] / nn, new[2, 2] / nn
    d = new[0, 0] * n0 + new[0, 1] * n1 + new[0, 2] * n2
    t0, t1, t2 = new[0, 0] - d * n0, new[0, 1] - d * n1, new[0, 2] - d * n2
    tn = max(math.sqrt(t0 * t0 + t1 * t1 + t2 * t2), 1e-12)
    t0, t1, t2 = t0 / tn, t1 / tn, t2 / tn
    out[0, 0], out[0, 1], out[0, 2] = t0, t1, t2
    out[1, 0], out[1, 1], out[1, 2] = n1 * t2 - n2 * t1, n2 * t0 - n0 * t2, n0 * t1 - n1 * t0
    out[2, 0], out[2, 1], out[2, 2] = n0, n1, n2


@njit
def _trial_cost(i, geo, y, pt, f, ax, ay):  # pragma: no cover
    """Exact-NNLS albedos and the squared residual of point i at frame f and roughness."""
    gram = np.empty(6)
    gram_of(i, geo[0], geo[1], geo[2], geo[3], geo[4], y, pt, f, ax, ay, gram)
    rd, rs = nnls2(gram[0], gram[1], gram[2], gram[3], gram[4])
    cost = (gram[5] - 2.0 * (rd * gram[3] + rs * gram[4]) + rd * rd * gram[0]
            + 2.0 * rd * rs * gram[1] + rs * rs * gram[2])
    return rd, rs, max(cost, 0.0)


@njit
def lm_point(i, wi, h, wo, led_factor, spec_factor, y, pt, s, frame, state, yy):  # pragma: no cover
    """LM for point i from ``frame`` (3, 3) and ``state`` = [ln αx, ln αy, ρd, ρs, cost,
    iterations, converged] (both updated in place); ``s``: the settings vector; ``pt``:
    Wᵀ (c, k) to fit measurements y = W m, or shape (0, 0) to fit lumitexels y."""
    geo = (wi, h, wo, led_factor, spec_factor)
    exact = s[EXACT] * yy
    if state[6] > 0 or state[4] <= exact:
        state[6] = 1.0
        return
    lam = s[LAM0]
    iso = s[ISO] > 0
    jtj = np.zeros((7, 7))
    g = np.zeros(7)
    a = np.zeros((7, 7))
    delta = np.zeros(7)
    rhs = np.zeros(7)
    frame_t = np.empty((3, 3))
    need_jac = True
    for _ in range(int(s[MAX_IT])):
        lax, lay = state[0], state[1]
        if need_jac:
            normal_equations_of(i, wi, h, wo, led_factor, spec_factor, y, pt, frame, math.exp(lax),
                                math.exp(lay), state[2], state[3], jtj, g)
            need_jac = False
        mean_diag = 0.0
        for r in range(7):
            mean_diag += jtj[r, r]
        floor = 1e-9 * max(mean_diag / 7.0, 1e-30)
        for r in range(7):
            for cc in range(7):
                a[r, cc] = jtj[r, cc]
            a[r, r] += lam * (max(jtj[r, r], 0.0) + floor) + 1e-30
        for r in range(7):
            rhs[r] = -g[r]
        if iso:
            tie_isotropic(a, rhs)
        solve_small(a, rhs, delta)
        if iso:
            delta[4] = delta[3]
        # a roughness on its bound that the step pushes further out is held fixed
        held_x = (lax <= s[LO] + 1e-6 and delta[3] < 0) or (lax >= s[HI] - 1e-6 and delta[3] > 0)
        held_y = (lay <= s[LO] + 1e-6 and delta[4] < 0) or (lay >= s[HI] - 1e-6 and delta[4] > 0)
        if held_x or held_y:
            for r, held in ((3, held_x), (4, held_y)):
                if held:
                    for cc in range(7):
                        a[r, cc] = 0.0
                        a[cc, r] = 0.0
                    a[r, r] = 1.0 + 1e-30
                    rhs[r] = 0.0
            solve_small(a, rhs, delta)
            if iso:
                delta[4] = delta[3]
        for r in range(7):
            if not math.isfinite(delta[r]):
                delta[r] = 0.0
        rot = math.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2)
        shrink = min(s[MAX_ROT] / max(rot, 1e-30), 1.0)
        rotate_frame(frame, delta[0] * shrink, delta[1] * shrink, delta[2] * shrink, frame_t)
        lax_t = min(max(lax + min(max(delta[3], -s[MAX_LA]), s[MAX_LA]), s[LO]), s[HI])
        lay_t = min(max(lay + min(max(delta[4], -s[MAX_LA]), s[MAX_LA]), s[LO]), s[HI])
        rd_t, rs_t, cost_t = _trial_cost(i, geo, y, pt, frame_t, math.exp(lax_t), math.exp(lay_t))
        cost = state[4]
        accept = frame_t[2, 2] >= s[NZ_MIN] and math.isfinite(cost_t) and cost_t < cost
        moved = max(rot, abs(lax_t - lax), abs(lay_t - lay))
        state[5] += 1.0
        if accept:
            small = (cost - cost_t <= s[FTOL] * cost) or moved <= s[XTOL]
            frame[:, :] = frame_t
            state[0], state[1], state[2], state[3], state[4] = lax_t, lay_t, rd_t, rs_t, cost_t
            need_jac = True
            lam = max(lam / 3.0, 1e-7)
            if small or cost_t <= exact:
                state[6] = 1.0
                return
        else:
            lam *= 4.0
            # a rejected step already below xtol: the point sits at its minimum
            if lam > s[LAM_MAX] or moved <= s[XTOL]:
                state[6] = 1.0
                return


@njit
def lm_points(idx, wi, h, wo, led_factor, spec_factor, y, pt, s, frames, states):  # pragma: no cover
    """lm_point for points idx[k] with frames[k] and states[k]."""
    for k in range(idx.shape[0]):
        i = idx[k]
        yy = 0.0
        for j in range(y.shape[1]):
            yy += y[i, j] * y[i, j]
        lm_point(i, wi, h, wo, led_factor, spec_factor, y, pt, s, frames[k], states[k], yy)
