"""The full click-through on the virtual rig, as ``lumistage studio --self-test DIR`` runs it."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


@pytest.mark.slow
def test_self_test_clicks_through_every_step(qapp, tmp_path, capsys):
    from app.studio.self_test import STEP_NAMES, run_self_test

    out = tmp_path / "shots"
    assert run_self_test(str(out), binning=8, all_renders=False) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1] == "READY"
    for step in STEP_NAMES:
        assert any(line.startswith(f"ok   {step}:") for line in lines), step
    names = {p.name.split("-", 1)[1] for p in out.glob("*.png")}
    for panel in ("rig.png", "calibrate.png", "patterns.png", "capture.png", "reconstruct.png",
                  "preview-relight.png", "preview-maps.png", "preview-compare.png", "export.png"):
        assert panel in names
    session = out / "sessions" / "self-test"
    assert (session / "manifest.json").exists() and (session / "maps" / "maps.json").exists()
    assert (session / "maps.glb").stat().st_size > 1000  # the export, beside the maps folder


def test_studio_and_open_commands_are_registered():
    from app.cli import main as cli_main

    parser = cli_main.build_parser()
    args = parser.parse_args(["studio", "--self-test", "x"])
    assert args.self_test == "x" and args.func.__module__ == "app.cli.cmd_studio"
    args = parser.parse_args(["open", "maps"])
    assert args.maps == "maps" and args.func.__module__ == "app.cli.cmd_open"
