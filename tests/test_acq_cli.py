"""``lumistage capture`` end to end, including a capture process killed mid-session and resumed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from app.cli.main import main
from pipeline.acquisition.session import Session

ROOT = Path(__file__).resolve().parent.parent


def test_capture_cli_with_model_then_resume_is_a_no_op(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["capture", "--model", "mini-16", "--camera", "virtual:woven-fabric", "--binning", "8",
                 "--sample-resolution", "64",
                 "--out", str(out)]) == 0
    session = Session.open(out)
    assert session.complete and session.num_images == 16
    assert session.manifest["model"]["sha256"] and session.manifest["camera"]["sample"] == "woven-fabric"
    stamps = [r["timestamp_utc"] for r in session.manifest["images"]]
    assert main(["capture", "--resume", "--out", str(out)]) == 0
    assert [r["timestamp_utc"] for r in Session.open(out).manifest["images"]] == stamps
    assert main(["capture", "--model", "mini-16", "--out", str(out)]) == 1
    assert "already holds a session" in capsys.readouterr().err


def test_capture_cli_needs_a_model_or_olat(tmp_path, capsys):
    assert main(["capture", "--out", str(tmp_path / "x")]) == 1
    assert "--model" in capsys.readouterr().err
    assert main(["capture", "--model", "mini-16", "--camera", "webcam", "--out", str(tmp_path / "y")]) == 1
    assert "virtual[:SAMPLE]" in capsys.readouterr().err


def test_killed_capture_resumes_without_redoing_images(tmp_path):
    out = tmp_path / "s"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli.main", "capture", "--model", "mini-16",
                             "--binning", "8", "--sample-resolution", "64", "--realtime",
                             "--exposure", "0.15", "--out", str(out)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    manifest = out / "manifest.json"
    deadline = time.monotonic() + 60
    done = 0
    while time.monotonic() < deadline and proc.poll() is None:
        if manifest.exists():
            try:
                done = len(json.loads(manifest.read_text())["images"])
            except (json.JSONDecodeError, OSError):
                pytest_fail = "manifest was caught half-written"
                raise AssertionError(pytest_fail) from None
            if done >= 3:
                break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)
    killed = Session.open(out)
    before = {r["index"]: r["sha256"] for r in killed.manifest["images"]}
    assert 3 <= len(before) < 16 and not killed.complete
    assert killed.verify(repair=False) == []
    assert main(["capture", "--resume", "--out", str(out)]) == 0
    final = Session.open(out)
    assert final.complete and final.verify(repair=False) == []
    after = {r["index"]: r["sha256"] for r in final.manifest["images"]}
    assert all(after[k] == v for k, v in before.items())
    stack = final.image_stack()
    assert stack.shape[0] == 16 and np.isfinite(stack).all()


def test_capture_cli_f_number_is_a_stop_of_the_virtual_lens_kept_by_resume(tmp_path, capsys):
    out = tmp_path / "s"
    base = ["capture", "--model", "mini-16", "--binning", "8", "--sample-resolution", "32"]
    assert main([*base, "--f-number", "8", "--out", str(out)]) == 0
    session = Session.open(out)
    assert session.manifest["aperture"] == {"f_number": 8.0, "mode": "fixed"}
    assert session.manifest["camera"]["f_number"] == 8.0
    capsys.readouterr()
    assert main(["capture", "--resume", "--f-number", "11", "--out", str(out)]) == 1
    assert "records its lens stop (f/8); --resume keeps it" in capsys.readouterr().err
    assert main([*base, "--f-number", "f/6", "--out", str(tmp_path / "t")]) == 1
    assert "--f-number 'f/6': expected auto or one of the lens' stops 4, 5.6, 8" in capsys.readouterr().err
    assert main([*base, "--f-number", "5.6", "--camera", "opencv:0", "--out", str(tmp_path / "u")]) == 1
    assert "--f-number: the program sets the lens stop of a virtual camera only" in capsys.readouterr().err
    assert not (tmp_path / "t").exists() and not (tmp_path / "u").exists()
    assert main([*base, "--out", str(tmp_path / "v")]) == 0  # auto: mini-16 clips nothing wide open
    assert Session.open(tmp_path / "v").manifest["aperture"]["f_number"] == 4.0
    assert "aperture f/4: no pattern saturates a sample pixel" in capsys.readouterr().out
