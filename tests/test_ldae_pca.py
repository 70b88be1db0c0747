"""The PCA baseline's principal directions: the subspace iteration used for large rigs agrees
with the exact eigensolve."""

from __future__ import annotations

import torch

from pipeline.ldae import pca


def test_subspace_iteration_finds_the_leading_principal_directions(mini_rig) -> None:
    from pipeline.physics.synthesis import fixed_set

    x = fixed_set(mini_rig, 3000, seed=5)
    mean = x.mean(dim=0)
    exact = pca.principal_components(x, mean, 16)  # 640 LEDs: the exact eigh path
    fast = pca._leading_directions(x, mean, 16)
    cos = (exact * fast).sum(dim=1).abs()
    assert float(cos.min()) > 0.999, cos
    assert torch.equal(fast, pca._leading_directions(x, mean, 16))  # seeded: repeatable
