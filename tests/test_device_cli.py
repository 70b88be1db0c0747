"""``lumistage virtual-rig serve`` in a real process, reached by the client over its URL."""

from __future__ import annotations

import signal
import subprocess
import sys

import numpy as np
import pytest

from pipeline.device import LedControllerClient


def serve(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "app.cli.main", "virtual-rig", "serve", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("args", [("--rig", "mini", "--port", "0"),
                                  ("--rig", "mini", "--pty", "--slots", "4")])
def test_serve_until_interrupted(args):
    proc = serve(*args)
    try:
        first = proc.stdout.readline()
        assert first.startswith("virtual LED controller for rig mini (640 LEDs"), first + proc.stderr.read()
        url = first.rsplit(" at ", 1)[1].strip()
        with LedControllerClient.open(url, timeout=2.0) as client:
            info = client.info()
            assert info.num_leds == 640 and info.slots == (4 if "--pty" in args else 64)
            client.upload_and_verify(np.full((2, 640), 17, np.uint8))
            client.show(1)
            assert client.status().shown_slot == 1
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_bad_port_is_one_line_error():
    proc = serve("--port", "70000")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert err.strip() == "lumistage: error: --port: 70000 is not a TCP port (0..65535)"
