"""The demo with a true rig apart from the rig file it believes (issue 16): both recorded, the
photographs really from the true rig, a model of another rig refused before anything is captured."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import LumistageError


def _olat_subset(mini_rig, every: int = 4):  # type: ignore[no-untyped-def]
    """A few LEDs of the top board as the OLAT rig (a short OLAT capture)."""
    from pipeline.physics.rig import rig_from_dict

    src = json.loads(json.dumps(mini_rig.source))
    top = next(b for b in src["boards"] if b["name"] == "top")
    top.update(columns=top["columns"] // every, rows=top["rows"] // every,
               pitch=[every * p for p in top["pitch"]])
    src["boards"] = [top]
    return rig_from_dict(src, "mini-top-sparse")


def _ideal():  # type: ignore[no-untyped-def]
    from pipeline.demo import SensorSetup

    return SensorSetup(sensor_effects=False, dark_frames=False, flat_field=False)


def test_demo_with_a_perturbed_true_rig_records_both_rigs(tmp_path: Path, mini_rig) -> None:  # type: ignore[no-untyped-def]
    from pipeline.acquisition.samples import load_sample
    from pipeline.acquisition.session import Session
    from pipeline.calibration.led_geometry import perturbed_rig
    from pipeline.demo import NOVEL_RENDERS, capture_virtual, read_report, run_demo_steps
    from pipeline.physics.rig import load_rig

    olat = _olat_subset(mini_rig)
    out = tmp_path / "demo"
    stages = [ev.stage for ev in run_demo_steps(out, "glossy-checker", resolution=8, binning=16,
                                                renders=NOVEL_RENDERS[:1], olat_rig=olat, sensor=_ideal(),
                                                true_rig="perturbed:3")]
    assert stages[-1] == "done"
    true = perturbed_rig(mini_rig, 3)
    rep = read_report(out / "report.json")
    assert rep["rig_file"]["hash"] == mini_rig.hash and rep["rig_file"]["name"] == "mini"
    assert rep["true_rig"]["hash"] == true.hash != mini_rig.hash
    assert "perturbed" in rep["true_rig"]["path"] and rep["true_rig"]["version"] == 2
    assert np.isfinite(rep["psnr_db_mean"]) and np.isfinite(rep["olat"]["psnr_db_mean"])
    assert load_rig(out / "true_rig.json").hash == true.hash  # the run keeps the rig it was shot with
    for name in ("session", "olat-session"):  # the sessions believe the rig file
        assert Session.open(out / name).rig().hash == mini_rig.hash

    # the photographs came from the true rig: the same OLAT capture on the nominal devices differs
    nominal_olat = tmp_path / "nominal-olat"
    for _ in capture_virtual(nominal_olat, mini_rig, load_sample("glossy-checker", 8), olat=True,
                             model=str(out / "model"), binning=16, seed=1, cancel=None, stage="olat",
                             olat_rig=olat, sensor=_ideal()):
        pass
    shot_true, shot_nominal = Session.open(out / "olat-session"), Session.open(nominal_olat)
    ratios = [float(shot_true.image(i).sum() / shot_nominal.image(i).sum()) for i in range(olat.num_leds)]
    assert max(abs(r - 1) for r in ratios) > 0.05  # Ψ exponents 0.3..2 and ±5 % power, far above noise

    with pytest.raises(LumistageError, match="made with true rig"):  # a resume must keep its rigs
        next(iter(run_demo_steps(out, "glossy-checker", resolution=8, binning=16, olat_rig=olat,
                                 sensor=_ideal(), true_rig="perturbed:4")))


def test_a_rig_file_the_model_was_not_trained_for_is_refused(tmp_path: Path, mini_rig,
                                                             capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[no-untyped-def]
    from app.cli.main import main
    from pipeline.calibration.led_geometry import perturbed_rig
    from pipeline.physics.rig import save_rig_dict

    rig_file = tmp_path / "calibrated.json"
    save_rig_dict(perturbed_rig(mini_rig, 2).source, rig_file)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--rig-file", str(rig_file), "--true-rig", "perturbed:2"]) != 0
    err = capsys.readouterr().err
    assert "this model was trained for the nominal rig 'mini'" in err
    assert "a calibrated rig needs a model trained for it: lumistage train --rig" in err
    assert not (out / "model").exists() and not (out / "session").exists()  # refused before anything

    assert main(["demo", "--out", str(out), "--true-rig", "perturbed:x"]) != 0
    assert "perturbed:SEED" in capsys.readouterr().err
    assert main(["demo", "--out", str(out), "--rig-file", "kang2018-gt"]) != 0
    assert "LEDs" in capsys.readouterr().err
