"""fit_lumitexels: anisotropic GGX and a local frame for every lumitexel (Sec. 7 of the paper).

Grey channel first (mean of R, G, B for colour input): robust start, then
Levenberg–Marquardt over the frame, αx, αy, ρd, ρs (compiled per point on the CPU,
batched in torch elsewhere: pipeline.fit.lm). Then, with frame and roughness fixed,
ρd and ρs per colour channel by NNLS. Points go through in chunks of bounded size, each
chunk entirely on ``device``; ``progress(done, total)`` is called after every chunk and
``cancel()`` is polled inside LM (see pipeline.fit.lm).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from pipeline.errors import CancelledError, LumistageError
from pipeline.fit import screen
from pipeline.fit.engines import FitEngine, select_engine
from pipeline.fit.engines.base import ColourFit
from pipeline.fit.flags import FitFlags
from pipeline.fit.lm import LmSettings, LmState, initial_state, levenberg_marquardt
from pipeline.fit.model import PointGeometry, point_geometry
from pipeline.fit.problem import colour_albedo  # noqa: F401  (re-exported: the fitter's colour NNLS)
from pipeline.fit.start import frame_from, ranked_starts
from pipeline.physics.lumitexel import RigTensors
from pipeline.physics.rig import Rig

DEFAULT_ALPHA = 0.1  # roughness reported for points that are not fitted (DARK, FEW_SAMPLES)
DARK_RATIO = 1e-3  # darker than a flat ρd = 0.001 diffuse point at the same place: DARK
NO_SPECULAR_SHARE = 1e-3
GRAZING_COS = 0.1
RETRY_RESIDUAL = 0.02  # relative grey residual above which other starts are tried ...
RETRY_FACTOR = 3.0  # ... when it is also this many times the chunk's median
# rigs with at least this many LEDs are fitted coarse to fine: starts and LM first on every
# other row and column of each board (a quarter of the LEDs), then LM on all of them
COARSE_MIN_LEDS = 2048
# the LM on all LEDs after the coarse one stops at the first accepted step that lowers the
# cost by less than this (relative): it starts at the coarse optimum, and on decoded
# lumitexels its further steps (ftol 1e-5) changed the cost by 0.1 % at the median while
# taking 6 iterations at 4x a coarse one's price (docs/fitting.md, "Coarse to fine")
FINE_FTOL = 1e-3


def coarse_leds(rig: Rig) -> np.ndarray | None:
    """Indices of every other row and column of every board, or None for small rigs."""
    if rig.num_leds < COARSE_MIN_LEDS:
        return None
    parts, start = [], 0
    for board in rig.boards:
        rows, cols = board.grid()
        parts.append(start + np.flatnonzero((rows % 2 == 0) & (cols % 2 == 0)))
        start += board.num_leds
    return np.concatenate(parts)


@dataclass
class FitResult:
    """Per-point fit (numpy). Canonical: αx >= αy, tangent along αx, modulo π with t·x̂ >= 0."""

    normal: np.ndarray  # (N, 3) world, unit, z > 0
    tangent: np.ndarray  # (N, 3) world, unit, ⟂ normal
    alpha_x: np.ndarray  # (N,)
    alpha_y: np.ndarray  # (N,)
    rho_d: np.ndarray  # (N, 3) linear RGB (grey input: three equal channels)
    rho_s: np.ndarray  # (N, 3)
    residual: np.ndarray  # (N,) ||model - target|| / ||target|| over the used entries (all channels)
    flags: np.ndarray  # (N,) uint32, FitFlags bits
    iterations: np.ndarray  # (N,) LM iterations spent

    def __len__(self) -> int:
        return int(self.normal.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def take(self, idx: np.ndarray | slice) -> FitResult:
        return FitResult(**{k: v[idx] for k, v in self.arrays().items()})

    @staticmethod
    def concatenate(parts: list[FitResult]) -> FitResult:
        return FitResult(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                            for f in fields(FitResult)})


def _as_tensor(x: np.ndarray | torch.Tensor, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    try:
        return torch.as_tensor(np.asarray(x, dtype=np.float32))
    except (TypeError, ValueError) as exc:
        raise LumistageError(f"{name}: not a numeric array ({exc})") from None


def check_inputs(rig: Rig, lumitexels: torch.Tensor, positions: torch.Tensor) -> None:
    """Shapes and the rig's LED count; NaN in lumitexels is flagged later, not fatal."""
    if lumitexels.ndim not in (2, 3) or (lumitexels.ndim == 3 and lumitexels.shape[1] != 3):
        raise LumistageError(f"lumitexels: shape {tuple(lumitexels.shape)} must be (N, c) grey "
                             "or (N, 3, c) RGB")
    c = int(lumitexels.shape[-1])
    if c != rig.num_leds:
        raise LumistageError(f"lumitexels: {c} entries per lumitexel, but rig {rig.name!r} has "
                             f"{rig.num_leds} LEDs")
    check_positions(positions, int(lumitexels.shape[0]), "lumitexels")


def check_positions(positions: torch.Tensor, n: int, of: str) -> None:
    """Positions (n, 3) mm, finite; ``of`` names what they must match in the message."""
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise LumistageError(f"positions: shape {tuple(positions.shape)} must be (N, 3) mm")
    if positions.shape[0] != n:
        raise LumistageError(f"positions: {positions.shape[0]} points, but {of} has {n}")
    if not bool(torch.isfinite(positions).all()):
        raise LumistageError("positions: contains NaN or infinite values")


def _entry_weights(rgb: torch.Tensor, saturation: float | None, given: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights (n, c) in [0, 1] and the saturated / invalid point masks.

    ``given`` (n, c): the capture's own weights (0 where a measurement was saturated)."""
    # one sum tells whether any entry is NaN or infinite (a finite sum: none is); the
    # per-entry test and the cleaned copy only for the chunks that have some, or whose
    # float32 sum overflows (then the exact test decides). float32: torch's float64 sum of
    # a float32 tensor is 20x slower (100 ms for 410 kang2018 points, 1 thread)
    if bool(torch.isfinite(rgb.sum())):
        finite = torch.ones(rgb.shape[0], rgb.shape[2], dtype=torch.bool, device=rgb.device)
        clean = rgb
    else:
        finite = torch.isfinite(rgb).all(dim=1)  # (n, c)
        clean = torch.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0)
    peak = clean.amax(dim=1)  # (n, c): brightest channel
    if saturation is not None:
        clipped = peak >= saturation
    else:
        # a plateau of >= 3 entries exactly at the maximum is a clipped highlight
        top = peak.amax(dim=-1, keepdim=True)
        at_top = (peak == top) & (top > 0)
        clipped = at_top & (at_top.sum(dim=-1, keepdim=True) >= 3)
    if given is not None:
        clipped = clipped | (given <= 0)
    weight = (finite & ~clipped).to(rgb.dtype)
    if given is not None:
        weight = weight * given.to(rgb.dtype)
    return weight, clipped.any(dim=-1), ~finite.all(dim=-1)


def canonical(frame: torch.Tensor, ax: torch.Tensor, ay: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normal, tangent, αx, αy with αx >= αy and the tangent's sign fixed (x, then y, >= 0)."""
    t, b, n = frame.unbind(1)
    swap = (ay > ax).unsqueeze(-1)
    t = torch.where(swap, b, t)
    key = t[:, 0] + 1e-3 * t[:, 1]
    t = torch.where((key < 0).unsqueeze(-1), -t, t)
    return n, t, torch.maximum(ax, ay), torch.minimum(ax, ay)


def _fit_chunk(engine: FitEngine, rig_t: RigTensors, rgb: torch.Tensor, pos: torch.Tensor,
               settings: LmSettings, saturation: float | None, cancel: Callable[[], bool] | None,
               coarse: torch.Tensor | None = None, given: torch.Tensor | None = None,
               geometry: PointGeometry | None = None, fine_lm: bool = True) -> FitResult:
    n_pts, dt, dev = rgb.shape[0], rgb.dtype, rgb.device
    flags = torch.zeros(n_pts, dtype=torch.int64, device=dev)
    # a chunk whose entries all count (finite, unclipped: the common case) is screened by one
    # compiled pass; the others, or off the CPU kernels, by the exact torch expressions
    grey = screen.clean_grey(rgb, saturation) if given is None else None
    weight = None
    if grey is None:
        weight, saturated, invalid = _entry_weights(rgb, saturation, given)
        if not bool((weight == 1).all()):  # entries left out: zero them
            rgb = torch.nan_to_num(rgb, nan=0.0, posinf=0.0, neginf=0.0) * weight.unsqueeze(1)
        else:
            weight = None
        grey = rgb.mean(dim=1)
        flags[saturated] |= int(FitFlags.SATURATED)
        flags[invalid] |= int(FitFlags.INVALID_INPUT)
    everything = weight is None
    # the caller's unweighted geometry is this chunk's as it stands when every entry counts
    geo = geometry if geometry is not None and everything else point_geometry(rig_t, pos, weight)

    # darkness relative to a flat, faint diffuse point at the same place (its Md: n = z); the
    # LEDs that light a point are counted on the geometry, whose factors carry the weights
    flat = frame_from(torch.tensor([[0.0, 0.0, 1.0]], dtype=dt, device=dev).expand(n_pts, 3))
    ref, lit = screen.lit_reference(geo)
    dark = torch.linalg.vector_norm(grey, dim=-1) <= DARK_RATIO * ref
    few = lit < 8
    flags[dark] |= int(FitFlags.DARK)
    flags[few & ~dark] |= int(FitFlags.FEW_SAMPLES)
    fit_idx = torch.nonzero(~dark & ~few).squeeze(-1)

    frame = flat.clone()
    ax = torch.full((n_pts,), DEFAULT_ALPHA, dtype=dt, device=dev)
    ay = ax.clone()
    iterations = torch.zeros(n_pts, dtype=torch.long, device=dev)
    if fit_idx.numel():
        # the points to fit as rows of the chunk's geometry: a copy of it for the lit points
        # of a chunk with dark ones would cost more than their fit's first iterations
        rows = fit_idx if fit_idx.numel() < n_pts else None
        cgeo = None
        if coarse is not None:  # the coarse LEDs' geometry computed, not gathered (a quarter of the work)
            cw = None if everything else weight[fit_idx][:, coarse]
            cgeo = point_geometry(rig_t.select(coarse), pos[fit_idx], cw)
        state = _fit_grey(engine, geo, grey, settings, cancel, coarse, fine_lm, cgeo, rows)
        del cgeo
        frame[fit_idx] = state.frame
        ax[fit_idx] = torch.exp(state.log_ax)
        ay[fit_idx] = torch.exp(state.log_ay)
        iterations[fit_idx] = state.iterations
        not_conv = torch.zeros(n_pts, dtype=torch.bool, device=dev)
        not_conv[fit_idx] = ~state.converged
        flags[not_conv] |= int(FitFlags.NOT_CONVERGED)

    # colour: every channel's albedos at the grey fit's frame and roughness, on all LEDs
    skipped = dark | few
    colour = engine.colour_fit(geo, rgb, frame, ax, ay)
    rho_d, rho_s, residual = colour.rho_d, colour.rho_s, colour.residual
    rho_d[skipped] = 0.0
    rho_s[skipped] = 0.0
    _post_flags(flags, geo, colour, frame, ax, ay, rho_s.mean(dim=1), grey, settings, skipped)
    if rho_d.shape[1] == 1:  # grey input: the same albedo in R, G, B
        rho_d, rho_s = rho_d.expand(-1, 3), rho_s.expand(-1, 3)
    normal, tangent, ax, ay = canonical(frame, ax, ay)
    return FitResult(
        normal=normal.cpu().numpy().astype(np.float32),
        tangent=tangent.cpu().numpy().astype(np.float32),
        alpha_x=ax.cpu().numpy().astype(np.float32),
        alpha_y=ay.cpu().numpy().astype(np.float32),
        rho_d=rho_d.cpu().numpy().astype(np.float32),
        rho_s=rho_s.cpu().numpy().astype(np.float32),
        residual=residual.cpu().numpy().astype(np.float32),
        flags=flags.cpu().numpy().astype(np.uint32),
        iterations=iterations.cpu().numpy().astype(np.int32),
    )


def _fit_grey(engine: FitEngine, geo: PointGeometry, y: torch.Tensor, settings: LmSettings,
              cancel: Callable[[], bool] | None, coarse: torch.Tensor | None = None,
              fine_lm: bool = True, cgeo: PointGeometry | None = None,
              rows: torch.Tensor | None = None) -> LmState:
    """LM from the best start; points left with a poor fit retry from their other starts.

    With ``coarse`` (LED indices), starts and LM run first on those LEDs only, and LM on
    all LEDs continues from the coarse result (unless ``fine_lm`` is False: then the coarse
    result, with albedos and cost on all LEDs, is the answer): most iterations then cost a
    quarter. The retries go the same way. ``rows``: fit only those points of ``geo`` and
    ``y`` (the state returned is theirs), without copying ``geo``. ``cgeo``: the fitted
    points' geometry on the coarse LEDs, when the caller has it.
    """
    if coarse is None:  # a small rig: its geometry is cheap to copy
        if rows is not None:
            geo, y = geo.select(rows), y[rows]
        starts = ranked_starts(geo, y, settings, engine=engine)
        state = levenberg_marquardt(geo, y, starts[0], settings, cancel, engine=engine)
        return _retry_poor(engine, geo, y, state, starts[1:], settings, cancel, None)
    if cgeo is None:
        cgeo = (geo if rows is None else geo.select(rows)).leds(coarse)
    yc = (y if rows is None else y[rows])[:, coarse]
    cstarts = ranked_starts(cgeo, yc, settings, engine=engine)
    fit = _CoarseToFine(engine, geo, y, cgeo, yc, rows, settings, cancel, fine_lm)
    return _retry_poor(engine, geo, y, fit.run(cstarts[0]), cstarts[1:], settings, cancel, fit)


def _on_all_leds(engine: FitEngine, geo: PointGeometry, y: torch.Tensor, coarse_state: LmState,
                 rows: torch.Tensor | None = None) -> LmState:
    """A coarse state's frame and roughness with albedos and cost on all LEDs (of the points
    ``rows`` of ``geo`` and ``y``, when given)."""
    return initial_state(geo, y, coarse_state.frame, torch.exp(coarse_state.log_ax),
                         torch.exp(coarse_state.log_ay), engine=engine, rows=rows)


def first_start(rig: Rig, geo: PointGeometry, y: torch.Tensor, settings: LmSettings) -> LmState:
    """The start the fitter's main LM run begins from, on all LEDs (the benchmark gives it
    to scipy): the best candidate, chosen on the coarse LEDs where the rig has them."""
    engine = select_engine(y.device)
    sub = coarse_leds(rig)
    if sub is None:
        return ranked_starts(geo, y, settings, engine=engine)[0]
    idx = torch.as_tensor(sub, device=y.device)
    s0 = ranked_starts(geo.leds(idx), y[:, idx], settings, engine=engine)[0]
    return _on_all_leds(engine, geo, y, s0)


@dataclass
class _CoarseToFine:
    """LM on the coarse LEDs, then on all of them, for points ``rows`` of the chunk's ``geo``
    and ``y`` (None: all); ``cgeo`` and ``yc`` are those points' on the coarse LEDs. States
    are the points' own (indexed 0 .. len(rows) - 1)."""

    engine: FitEngine
    geo: PointGeometry
    y: torch.Tensor
    cgeo: PointGeometry
    yc: torch.Tensor
    rows: torch.Tensor | None
    settings: LmSettings
    cancel: Callable[[], bool] | None
    fine_lm: bool = True

    def chunk_rows(self, idx: torch.Tensor) -> torch.Tensor:
        """The chunk's rows of the fitted points ``idx``."""
        return idx if self.rows is None else self.rows[idx]

    def run(self, start: LmState) -> LmState:
        """Every point from its ``start`` (a coarse state)."""
        cs = levenberg_marquardt(self.cgeo, self.yc, start, self.settings, self.cancel, engine=self.engine)
        every = torch.arange(len(self.cgeo), device=self.y.device)
        state = self.lift(cs, every)
        if not self.fine_lm:
            state.converged = cs.converged
            return state
        return self.fine(state, every)

    def lift(self, coarse_state: LmState, idx: torch.Tensor) -> LmState:
        """Coarse states of the points ``idx`` with albedos and cost on all LEDs (and the
        coarse iterations; not converged on all LEDs yet)."""
        state = _on_all_leds(self.engine, self.geo, self.y, coarse_state, rows=self.chunk_rows(idx))
        state.iterations = coarse_state.iterations
        return state

    def fine(self, state: LmState, idx: torch.Tensor) -> LmState:
        """LM on all LEDs for the points ``idx`` from their ``state`` (to FINE_FTOL)."""
        settings = replace(self.settings, ftol=max(self.settings.ftol, FINE_FTOL))
        return levenberg_marquardt(self.geo, self.y, state, settings, self.cancel, engine=self.engine,
                                   rows=self.chunk_rows(idx))


def _retry_poor(engine: FitEngine, geo: PointGeometry, y: torch.Tensor, state: LmState,
                alternatives: list[LmState], settings: LmSettings, cancel: Callable[[], bool] | None,
                coarse_to_fine: _CoarseToFine | None) -> LmState:
    """Points whose fit is poor try every alternative start; each keeps its best result.

    Without ``coarse_to_fine``, ``geo`` and ``y`` are the fitted points'; with it, its own
    (the chunk's, with the fitted points' rows)."""
    target = y if coarse_to_fine is None or coarse_to_fine.rows is None else y[coarse_to_fine.rows]
    norm = torch.linalg.vector_norm(target, dim=-1)
    rel = torch.sqrt(state.cost) / torch.clamp(norm, min=1e-30)
    # "poor": well above the typical residual of this chunk (which reflects its noise level)
    threshold = max(RETRY_RESIDUAL, RETRY_FACTOR * float(rel.median()))
    retry = torch.nonzero(rel > threshold).squeeze(-1)
    if retry.numel() == 0 or not alternatives:
        return state
    # all alternatives of all poor points in one batch: one LM run, not one per start; the
    # subsets as rows of the chunk's geometry (copying it cost 11 % of a kang2018 fit)
    k, m = len(alternatives), retry.numel()
    rep = retry.repeat(k)
    alts = [alt.take(retry) for alt in alternatives]
    stacked = LmState(*(torch.cat([getattr(a, f) for a in alts]) for f in LmState.__dataclass_fields__))
    if coarse_to_fine is None:
        cand = levenberg_marquardt(geo, y, stacked, settings, cancel, engine=engine, rows=rep)
    else:
        # coarse LM for every alternative, then all LEDs only for each point's best of them
        fit = coarse_to_fine
        cs = levenberg_marquardt(fit.cgeo, fit.yc, stacked, settings, cancel, engine=engine, rows=rep)
        lifted = fit.lift(cs, rep)
        pick = torch.argmin(lifted.cost.view(k, m), dim=0) * m + torch.arange(m, device=y.device)
        best_alt = lifted.take(pick)
        # a start whose coarse LM converged keeps that (its LM on all LEDs is skipped)
        best_alt.converged = cs.converged[pick]
        cand = fit.fine(best_alt, retry) if fit.fine_lm else best_alt
        k = 1
    best = state.take(retry)
    for j in range(k):
        c = cand.take(torch.arange(j * m, (j + 1) * m, device=y.device))
        better = c.cost < best.cost
        for f in best.__dataclass_fields__:
            getattr(best, f)[better] = getattr(c, f)[better]
    for f in state.__dataclass_fields__:
        getattr(state, f)[retry] = getattr(best, f)
    return state


def _post_flags(flags: torch.Tensor, geo: PointGeometry, colour: ColourFit, frame: torch.Tensor,
                ax: torch.Tensor, ay: torch.Tensor, rho_s: torch.Tensor, grey: torch.Tensor,
                settings: LmSettings, skipped: torch.Tensor) -> None:
    spec_norm = rho_s * colour.spec_norm
    nospec = spec_norm < NO_SPECULAR_SHARE * torch.linalg.vector_norm(grey, dim=-1)
    flags[nospec & ~skipped] |= int(FitFlags.NO_SPECULAR)
    ratio = torch.maximum(ax, ay) / torch.minimum(ax, ay)
    flags[(ratio < 1.05) & ~nospec & ~skipped] |= int(FitFlags.ISOTROPIC)
    n = frame[:, 2]
    cos_o = torch.sum(n * geo.wo, dim=-1)
    grazing = (n[:, 2] < GRAZING_COS) | (cos_o < GRAZING_COS)
    flags[grazing & ~skipped] |= int(FitFlags.GRAZING)
    # the lobe's peak falls between LEDs: only its tail is seen, which trades ρs against α
    assert colour.lobe_s_min is not None
    flags[(colour.lobe_s_min > 2.0) & ~nospec & ~skipped] |= int(FitFlags.LOBE_UNDERSAMPLED)
    lo, hi = settings.alpha_min * 1.001, settings.alpha_max * 0.999
    at_bound = (torch.minimum(ax, ay) <= lo) | (torch.maximum(ax, ay) >= hi)
    flags[at_bound & ~nospec & ~skipped] |= int(FitFlags.ALPHA_AT_BOUND)


def fit_lumitexels(
    rig: Rig,
    lumitexels: np.ndarray | torch.Tensor,
    positions: np.ndarray | torch.Tensor,
    device: str = "cpu",
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    settings: LmSettings | None = None,
    saturation: float | None = None,
    dtype: torch.dtype = torch.float32,
    weights: np.ndarray | torch.Tensor | None = None,
    geometry: PointGeometry | None = None,
    fine_lm: bool = True,
) -> FitResult:
    """Fit every lumitexel (N, c) grey or (N, 3, c) RGB seen at ``positions`` (N, 3) mm.

    ``saturation``: lumitexel value at and above which entries count as clipped (left out
    and flagged); without it a plateau of >= 3 entries at the maximum counts as clipped.
    ``dtype``: float32 (default, fast) or float64 (about twice the time; resolves the
    lobe-tail ambiguities of noise-free data further, see docs/fitting.md).
    ``weights`` (N, c) in [0, 1]: the capture's weight of each entry (0: saturated, left out
    and the point flagged SATURATED; a fraction: down-weighted).
    ``geometry``: ``point_geometry`` of ``positions`` on ``device`` in ``dtype`` (unweighted),
    when the caller has it already (a reconstruction shares it with the refinement and the
    confidence); it is used wherever every entry of a point counts.
    ``fine_lm``: on coarse-to-fine rigs, continue LM on all LEDs after the coarse LEDs (the
    paper's fit of the whole lumitexel). False stops at the coarse LEDs' solution (albedos,
    colour, residual and flags are still of all LEDs): for a caller that refines every point
    on all LEDs afterwards (reconstruction, pipeline.fit.refine), where the fine stage's fit to
    the decoder's errors is undone anyway (docs/fitting.md).
    Raises CancelledError when ``cancel()`` turns true.
    """
    lum = _as_tensor(lumitexels, "lumitexels")
    pos = _as_tensor(positions, "positions")
    check_inputs(rig, lum, pos)
    settings = settings or LmSettings()
    rig_t = RigTensors.from_rig(rig, device, dtype)
    sub = coarse_leds(rig)
    coarse = None if sub is None else torch.as_tensor(sub, device=device)
    n = int(lum.shape[0])
    engine = select_engine(device)  # the one choice of engine for this fit
    step = max(16, engine.chunk_elements // rig.num_leds)
    given = None if weights is None else _as_tensor(weights, "weights")
    if given is not None and tuple(given.shape) != (n, rig.num_leds):
        raise LumistageError(f"weights: shape {tuple(given.shape)} must be ({n}, {rig.num_leds})")
    if geometry is not None and (len(geometry) != n or geometry.led_factor.shape[1] != rig.num_leds):
        raise LumistageError(f"geometry: {len(geometry)} points x {geometry.led_factor.shape[1]} LEDs, "
                             f"but the fit has {n} x {rig.num_leds}")
    parts = []
    for start in range(0, n, step):
        if cancel is not None and cancel():
            raise CancelledError("fitting cancelled")
        sl = slice(start, min(n, start + step))
        rgb = lum[sl].to(device=device, dtype=dtype)
        rgb = rgb.unsqueeze(1) if rgb.ndim == 2 else rgb
        w = None if given is None else given[sl].to(device=device, dtype=dtype)
        with torch.no_grad():
            geo = None if geometry is None else geometry.part(sl)
            parts.append(_fit_chunk(engine, rig_t, rgb, pos[sl].to(device=device, dtype=dtype),
                                    settings, saturation, cancel, coarse, w, geo, fine_lm))
        if progress is not None:
            progress(sl.stop, n)
    if not parts:
        return _empty()
    return FitResult.concatenate(parts)


def _empty() -> FitResult:
    z3 = np.zeros((0, 3), np.float32)
    z = np.zeros(0, np.float32)
    return FitResult(z3, z3.copy(), z, z.copy(), z3.copy(), z3.copy(), z.copy(),
                     np.zeros(0, np.uint32), np.zeros(0, np.int32))

