"""The command line: every subcommand has --help, and the benchmarks print their figures."""

from __future__ import annotations

import argparse
import json

import pytest

from app.cli.main import build_parser, main


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found.append((*prefix, name))
                found.extend(_commands(sub, (*prefix, name)))
    return found


def test_help_lists_subcommands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for name in ("rig", "lumitexel", "bench"):
        assert name in out


def test_every_subcommand_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    commands = _commands(build_parser())
    assert ("rig", "info") in commands and ("bench", "synth") in commands
    for command in commands:
        with pytest.raises(SystemExit) as info:
            main([*command, "--help"])
        assert info.value.code == 0, command
        assert "usage: lumistage" in capsys.readouterr().out


def test_bench_synth_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "synth", "--rig", "mini", "--seconds", "0.2", "--batch", "64",
                 "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["rig"] == "mini" and rows[0]["lumitexels_per_s"] > 0
    assert rows[0]["ns_per_led_evaluation"] > 0


def test_studio_without_a_display_says_what_to_do(monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import sys

    for name in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main(["studio", "--no-connect"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no display" in err[0] and "xvfb-run" in err[0] and "--self-test" in err[0]
