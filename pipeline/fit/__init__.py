"""BRDF fitting (Sec. 7 of Kang et al. 2018): anisotropic GGX and a local frame per lumitexel.

Interface B of the project: ``fit_lumitexels(rig, lumitexels, positions, device, progress,
cancel) -> FitResult`` and the ``FitFlags`` bits. See docs/fitting.md.
"""

from pipeline.fit.fitter import FitResult, fit_lumitexels
from pipeline.fit.flags import FitFlags

__all__ = ["FitFlags", "FitResult", "fit_lumitexels"]
