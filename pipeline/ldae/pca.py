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

# Up to this many LEDs the covariance is eigendecomposed exactly (float64); above it, a full
# eigensolve of the c x c covariance (10,240^2 on the paper's rig: ~10^13 flops for the
# covariance and as much again for eigh, about an hour on one core) is replaced by a
# randomized subspace iteration for the k leading directions only.
EXACT_EIGH_MAX_LEDS = 4096
SUBSPACE_OVERSAMPLING = 16
SUBSPACE_ITERATIONS = 12


def principal_components(lumitexels: torch.Tensor, mean: torch.Tensor, k: int) -> torch.Tensor:
    """The k leading principal directions (k, c) of lumitexels (N, c)."""
    if lumitexels.shape[1] > EXACT_EIGH_MAX_LEDS:
        return _leading_directions(lumitexels, mean, k)
    x = lumitexels.double() - mean.double()
    cov = x.t() @ x / max(1, x.shape[0] - 1)
    vals, vecs = torch.linalg.eigh(cov)
    order = torch.argsort(vals, descending=True)[:k]
    return vecs[:, order].t().float()


def _leading_directions(lumitexels: torch.Tensor, mean: torch.Tensor, k: int) -> torch.Tensor:
    """Randomized subspace iteration (Halko, Martinsson & Tropp 2011, Alg. 4.4) on the centred
    data, k + oversampling directions, re-orthonormalised each pass; then the exact
    eigenvectors of the covariance restricted to that subspace. Seeded, so repeatable."""
    x = lumitexels.float() - mean.float()
    gen = torch.Generator().manual_seed(0)
    q = torch.linalg.qr(torch.randn(x.shape[1], k + SUBSPACE_OVERSAMPLING, generator=gen)).Q
    for _ in range(SUBSPACE_ITERATIONS):
        q = torch.linalg.qr(x.t() @ (x @ q)).Q  # (c, k+p): power iteration on the covariance
    y = (x @ q).double()
    small = y.t() @ y / max(1, x.shape[0] - 1)  # the covariance in the subspace, (k+p)^2
    vals, vecs = torch.linalg.eigh(small)
    order = torch.argsort(vals, descending=True)[:k]
    return (q.double() @ vecs[:, order]).t().float()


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
