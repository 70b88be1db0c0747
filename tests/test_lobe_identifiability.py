"""lumistage experiment lobe-identifiability: the refinement from the truth, through a model's patterns."""

from __future__ import annotations

import pytest

from pipeline.errors import LumistageError
from pipeline.experiments.lobe_identifiability import MATERIALS, Material, identifiability, parse_material


def test_materials_parse_by_name_or_by_four_numbers() -> None:
    assert parse_material("checker-red") == ("checker-red", MATERIALS["checker-red"])
    assert parse_material("0.5:0.2:0.1:0.05")[1] == Material(0.5, 0.2, 0.1, 0.05)
    for bad in ("shiny", "0.5:0.2:0.1", "0.5:0.2:0:0.1", "2:0.2:0.1:0.1"):
        with pytest.raises(LumistageError, match="material"):
            parse_material(bad)


def test_noise_free_measurements_keep_the_truth_and_noise_moves_the_lobe() -> None:
    rows = identifiability(["mini-16"], ["0.3:0.6:0.08:0.2"], [0.0, 0.05], points=8, log=lambda s: None)
    by = {(r["patterns"], r["noise"], r["stop"]): r for r in rows}
    assert set(by) == {(p, n, s) for n in (0.0, 0.05)
                       for p, s in (("mini-16", "stop 1 %"), ("mini-16", "converged"), ("OLAT", "fitter"))}
    exact = by[("mini-16", 0.0, "converged")]
    assert exact["roughness_rel_error_median"] < 1e-3
    assert exact["lumitexel_rel_error_median"] < 1e-3
    assert exact["grey_residual_at_truth_median"] < 1e-6  # float32 rounding of the mean
    noisy = by[("mini-16", 0.05, "converged")]
    # at 5 % noise the 16 measurements are fitted better than the truth fits them: the lobe moves
    assert noisy["grey_residual_at_truth_median"] > 0.02
    assert noisy["roughness_rel_error_median"] > 0.01
    # the OLAT fit sees 640 values a point and stays close
    assert by[("OLAT", 0.05, "fitter")]["roughness_rel_error_median"] < noisy["roughness_rel_error_median"]


def test_models_of_different_rigs_are_refused() -> None:
    with pytest.raises(LumistageError, match="different rigs"):
        identifiability(["mini-16", "kang2018-32"], ["checker-red"], [0.0], points=2, log=lambda s: None)


def test_the_isotropy_test_row_keeps_an_isotropic_lobe_isotropic() -> None:
    """``isotropic_test``: a third row per model, refined as the reconstruction refines; at 2 %
    noise an isotropic truth stays isotropic there, where the plain refinement stretches it."""
    rows = identifiability(["mini-16"], ["0.3:0.6:0.1:0.1"], [0.02], points=12, olat=False,
                           log=lambda s: None, isotropic_test=True)
    by = {r["stop"]: r for r in rows}
    assert set(by) == {"stop 1 %", "converged", "stop 1 % + test"}
    assert by["stop 1 % + test"]["isotropic_share"] >= 0.75
    assert by["converged"]["isotropic_share"] == 0.0
