"""PCA lighting patterns (the Sec. 8.2 baseline), made physical by an affine map into [0, 1].

The first # principal components v_k of mean-subtracted training lumitexels take both
signs, which LEDs cannot show. Each is mapped on its own into [0, 1],

    p_k = (s_k v_k - min(s_k v_k)) / (max(s_k v_k) - min(s_k v_k)),

with the sign s_k chosen so that s_k v_k sums to a nonnegative value (the brighter of the
two possible patterns), then quantized to 8 bits like any pattern. A measurement under p_k
is an affine combination of the projection on v_k and the total lumitexel (the all-on
pattern), so no information in the component is lost; a decoder (or the pseudo-inverse
of the pattern matrix) sees exactly what the hardware would measure.
"""

from __future__ import annotations

import torch

from pipeline.physics.rig import Rig
from pipeline.physics.synthesis import LumitexelStream


def principal_components(lumitexels: torch.Tensor, mean: torch.Tensor, k: int) -> torch.Tensor:
    """The k leading principal directions (k, c) of lumitexels (N, c), float64 eigensolve."""
    x = lumitexels.double() - mean.double()
    cov = x.t() @ x / max(1, x.shape[0] - 1)
    vals, vecs = torch.linalg.eigh(cov)
    order = torch.argsort(vals, descending=True)[:k]
    return vecs[:, order].t().float()


def physical_patterns(components: torch.Tensor) -> torch.Tensor:
    """Affine map of each component into [0, 1] (see the module docstring), then 8 bits."""
    sign = torch.where(components.sum(dim=1, keepdim=True) >= 0, 1.0, -1.0)
    v = components * sign
    lo = v.min(dim=1, keepdim=True).values
    hi = v.max(dim=1, keepdim=True).values
    p = (v - lo) / (hi - lo).clamp(min=1e-12)
    return torch.round(p * 255.0) / 255.0


def pca_patterns(rig: Rig, num_patterns: int, mean: torch.Tensor, samples: int, seed: int,
                 distribution: str = "anisotropic", device: str = "cpu") -> torch.Tensor:
    """(#, c) patterns in [0, 1] (8-bit exact) from ``samples`` synthetic lumitexels."""
    stream = LumitexelStream(rig, 4096, seed=seed, device=device, distribution=distribution)
    parts, left = [], samples
    while left > 0:
        params = stream.sample(min(4096, left))
        with torch.no_grad():
            parts.append(params.render(stream.tensors).cpu())
        left -= len(params)
    comps = principal_components(torch.cat(parts), mean.cpu(), num_patterns)
    return physical_patterns(comps)
