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


def test_studio_on_a_stale_display_says_so_instead_of_qt_aborting(monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str],
                                                                   tmp_path) -> None:
    """DISPLAY left behind by a closed ssh -X session or a stopped Xvfb: Qt's xcb platform aborts
    the process ("could not connect to display"); the studio checks the server answers first."""
    import socket
    import sys

    from app.studio import display

    for name in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(display, "X11_SOCKETS", tmp_path)
    monkeypatch.setenv("DISPLAY", ":977")
    assert main(["studio", "--no-connect"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no X server answers on DISPLAY=:977" in err[0] and "--self-test" in err[0]

    # a local server's socket, and a TCP one (DISPLAY=host:N is port 6000 + N): both answer
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(tmp_path / "X977"))
    server.listen(1)
    try:
        assert display.display_problem() is None
    finally:
        server.close()
    with socket.socket() as tcp:
        tcp.bind(("127.0.0.1", 0))
        port = tcp.getsockname()[1]
        if port > 6000:  # a display number for it
            tcp.listen(1)
            monkeypatch.setenv("DISPLAY", f"127.0.0.1:{port - 6000}.0")
            assert display.display_problem() is None
    monkeypatch.setenv("DISPLAY", "not a display name")  # left for Qt to judge
    assert display.display_problem() is None


def test_always_anisotropic_reaches_the_reconstruction_and_the_batch(monkeypatch) -> None:
    parser = build_parser()
    args = parser.parse_args(["reconstruct", "S", "--out", "M", "--always-anisotropic"])
    assert args.isotropic_test is False
    assert parser.parse_args(["reconstruct", "S", "--out", "M"]).isotropic_test is True
    batch = parser.parse_args(["batch", "reconstruct", "S", "--out-root", "R", "--always-anisotropic"])
    assert batch.isotropic_test is False
    seen = {}

    def steps(*_a, **kw):
        seen.update(kw)
        raise SystemExit(3)  # stop before any maps are read
    monkeypatch.setattr("pipeline.reconstruct.reconstruct_steps", steps)
    with pytest.raises(SystemExit):
        args.func(args)
    assert seen["isotropic_test"] is False
