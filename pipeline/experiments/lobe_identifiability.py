"""``lumistage experiment lobe-identifiability``: do a model's patterns pin a lobe down under noise?

The question behind the kang2018 demo's worst renders: is a sharp lobe lost by the decoder
(a poor start) or by the measurements themselves? This experiment takes the decoder out.
Points of a known material are rendered on the model's rig (flat, at random places in the
sample region), measured through the model's uint8 patterns with relative Gaussian noise
per colour channel, and refined against those measurements by the reconstruction's own
measurement-space refinement (``pipeline.fit.refine``, restarts and isotropy test off:
what the anisotropic model alone makes of the measurements), **started at the
ground truth**. If the fit leaves the truth, the # measurements at that noise do not tell
the true lobe from the one it moves to; no decoder can fix that. The OLAT fit of the same
points (every LED's value with the same relative noise, fitted from the fitter's own
starts) shows what the rig itself resolves.

Each row reports the refinement stopped at the noise level (the reconstruction's rule)
and run to convergence, with the median relative error of the sorted roughness pair (as
the demo scores it) and the median relative L2 error of the fitted lumitexel over every
LED of the rig (how far a relit render under single LEDs moves). Slow; never part of the tests.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.errors import LumistageError

Log = Callable[[str], None]


@dataclass(frozen=True)
class Material:
    """A grey material on a flat sample: the tangent runs along x (αx along it)."""

    rho_d: float
    rho_s: float
    alpha_x: float
    alpha_y: float


# the texel kinds of the built-in samples (pipeline.acquisition.samples), grey albedos
MATERIALS = {
    "checker-cream": Material(0.683, 0.35, 0.15, 0.15),  # glossy-checker, the α 0.15 squares
    "checker-red": Material(0.253, 0.6, 0.06, 0.06),  # glossy-checker, the α 0.06 squares
    "brushed-disc": Material(0.03, 0.9, 0.03, 0.22),  # brushed-metal inside the disc
    "brushed-surround": Material(0.083, 0.05, 0.3, 0.3),  # brushed-metal outside it
}


def parse_material(text: str) -> tuple[str, Material]:
    """A name from MATERIALS or ``rho_d:rho_s:alpha_x:alpha_y``."""
    if text in MATERIALS:
        return text, MATERIALS[text]
    try:
        rd, rs, ax, ay = (float(v) for v in text.split(":"))
    except ValueError:
        raise LumistageError(f"material {text!r}: expected one of {', '.join(MATERIALS)} "
                             "or rho_d:rho_s:alpha_x:alpha_y") from None
    if not (0 <= rd <= 1 and 0 <= rs <= 1 and 0 < ax <= 1 and 0 < ay <= 1):
        raise LumistageError(f"material {text!r}: albedos must be in [0, 1] and roughness in (0, 1]")
    return text, Material(rd, rs, ax, ay)


def _truth(rig, material: Material, n: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    from pipeline.physics.synthesis import sample_positions

    position = sample_positions(n, rig.sample_region, gen, torch.device("cpu"), torch.float32)
    return {"position": position,
            "normal": torch.tensor([0.0, 0.0, 1.0]).repeat(n, 1),
            "tangent": torch.tensor([1.0, 0.0, 0.0]).repeat(n, 1),
            "rho_d": torch.full((n,), material.rho_d), "rho_s": torch.full((n,), material.rho_s),
            "alpha_x": torch.full((n,), material.alpha_x), "alpha_y": torch.full((n,), material.alpha_y)}


def _scores(rig_t, truth: dict[str, torch.Tensor], lumitexel: torch.Tensor, fit) -> dict[str, float]:
    from pipeline.physics.lumitexel import render_lumitexels

    ax, ay = torch.as_tensor(fit.alpha_x), torch.as_tensor(fit.alpha_y)
    fitted = render_lumitexels(rig_t, truth["position"], torch.as_tensor(fit.normal),
                               torch.as_tensor(fit.tangent), torch.as_tensor(fit.rho_d.mean(axis=1)),
                               torch.as_tensor(fit.rho_s.mean(axis=1)), ax, ay)
    err = ((fitted - lumitexel).norm(dim=1) / lumitexel.norm(dim=1).clamp(min=1e-12)).numpy()
    pair_fit = np.sort(np.stack([fit.alpha_x, fit.alpha_y], -1), -1)
    pair_true = np.sort(np.stack([truth["alpha_x"].numpy(), truth["alpha_y"].numpy()], -1), -1)
    return {"roughness_rel_error_median": float(np.median(np.abs(pair_fit / pair_true - 1))),
            "alpha_larger_median": float(np.median(pair_fit[:, 1])),
            "alpha_smaller_median": float(np.median(pair_fit[:, 0])),
            "rho_s_median": float(np.median(fit.rho_s.mean(axis=1))),
            "isotropic_share": float(np.mean(fit.alpha_x == fit.alpha_y)),
            "lumitexel_rel_error_median": float(np.median(err)),
            "lumitexel_rel_error_p90": float(np.quantile(err, 0.9))}


def _fit_at_truth(truth: dict[str, torch.Tensor]):
    from pipeline.fit.fitter import FitResult

    n = len(truth["position"])
    return FitResult(normal=truth["normal"].numpy().copy(), tangent=truth["tangent"].numpy().copy(),
                     alpha_x=truth["alpha_x"].numpy().copy(), alpha_y=truth["alpha_y"].numpy().copy(),
                     rho_d=np.repeat(truth["rho_d"].numpy()[:, None], 3, axis=1),
                     rho_s=np.repeat(truth["rho_s"].numpy()[:, None], 3, axis=1),
                     residual=np.zeros(n, np.float32), flags=np.zeros(n, np.uint32),
                     iterations=np.zeros(n, np.int32))


def identifiability(models: Sequence[str], materials: Sequence[str], noises: Sequence[float],
                    points: int = 48, seed: int = 0, olat: bool = True, log: Log = print,
                    isotropic_test: bool = False) -> list[dict[str, object]]:
    """One row per (patterns, material, noise, stop): the fit's scores (``_scores``).

    ``isotropic_test``: a third refinement per model, stopped at 1 % with the reconstruction's
    isotropy test (pipeline.fit.refine.ISOTROPIC_TEST_CHI2), stop "stop 1 % + test"."""
    from pipeline.fit import fit_lumitexels
    from pipeline.fit.refine import DEFAULT_NOISE, refine_with_measurements
    from pipeline.ldae.modelio import load_model, rig_of_model
    from pipeline.physics.lumitexel import RigTensors, render_lumitexels

    if points < 1:
        raise LumistageError(f"points: {points} must be >= 1")
    if any(not 0 <= s < 0.5 for s in noises):
        raise LumistageError(f"noise levels must be in [0, 0.5), got {list(noises)}")
    loaded = [load_model(name) for name in models]
    rigs = {m.rig_name for m in loaded}
    if len(rigs) != 1:
        raise LumistageError(f"the models are for different rigs ({', '.join(sorted(rigs))}): "
                             "compare the models of one rig")
    rig = rig_of_model(loaded[0])
    for model in loaded[1:]:
        model.check_rig(rig)
    rig_t = RigTensors.from_rig(rig, "cpu", torch.float32)
    rows: list[dict[str, object]] = []

    def add(patterns: str, material: str, noise: float, stop: str, scores: dict[str, float]) -> None:
        rows.append({"patterns": patterns, "material": material, "noise": noise, "stop": stop, **scores})
        log(f"{patterns:18s} {material:16s} noise {noise:5.3f} {stop:10s} roughness error "
            f"{100 * scores['roughness_rel_error_median']:5.1f} % (α {scores['alpha_larger_median']:.3f}, "
            f"{scores['alpha_smaller_median']:.3f})  lumitexel error "
            f"{100 * scores['lumitexel_rel_error_median']:5.1f} % "
            f"(p90 {100 * scores['lumitexel_rel_error_p90']:5.1f} %)  ρs {scores['rho_s_median']:.3f}"
            f"  isotropic {100 * scores['isotropic_share']:.0f} %"
            + (f"  grey residual at the truth {100 * scores['grey_residual_at_truth_median']:.2f} %"
               if "grey_residual_at_truth_median" in scores else ""))

    for material_name, material in (parse_material(t) for t in materials):
        for noise in noises:
            gen = torch.Generator().manual_seed(seed)  # the same points and noise for every model
            truth = _truth(rig, material, points, gen)
            with torch.no_grad():
                m = render_lumitexels(rig_t, truth["position"], truth["normal"], truth["tangent"],
                                      truth["rho_d"], truth["rho_s"], truth["alpha_x"], truth["alpha_y"])
            channel_noise = torch.randn((points, 3, rig.num_leds), generator=gen)
            for model_name, model in zip(models, loaded, strict=True):
                patterns = model.patterns_quantized().float().cpu()
                clean = (m @ patterns.t())[:, None, :]
                eps = torch.randn((points, 3, patterns.shape[0]),
                                  generator=torch.Generator().manual_seed(seed + 1))
                measured = (clean * (1 + noise * eps)).numpy()
                # what the reconstruction's stopping rule sees at the truth: the relative grey residual
                grey = measured.mean(axis=1)
                at_truth = float(np.median(np.linalg.norm(grey - clean[:, 0].numpy(), axis=1)
                                           / np.maximum(np.linalg.norm(grey, axis=1), 1e-30)))
                # the reconstruction's stop (its default noise level) and no stop at all; and with
                # the isotropy test, as the reconstruction refines
                runs = [("stop 1 %", DEFAULT_NOISE, False), ("converged", 0.0, False)]
                if isotropic_test:
                    runs.append(("stop 1 % + test", DEFAULT_NOISE, True))
                for stop_name, stop, test in runs:
                    fit = refine_with_measurements(rig, _fit_at_truth(truth), measured, patterns,
                                                   truth["position"].numpy(), noise=stop, restarts=False,
                                                   isotropic_test=test)
                    add(model_name, material_name, noise, stop_name,
                        {**_scores(rig_t, truth, m, fit), "grey_residual_at_truth_median": at_truth})
            if olat:
                rgb = (m[:, None, :] * (1 + noise * channel_noise)).numpy()
                fit = fit_lumitexels(rig, rgb, truth["position"].numpy())
                add("OLAT", material_name, noise, "fitter", _scores(rig_t, truth, m, fit))
    return rows
