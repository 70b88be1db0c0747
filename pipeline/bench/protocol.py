"""Round-trip timings of the client against the virtual controller: ``python -m pipeline.bench.protocol``.

Measures what the protocol and the host cost on this machine, with no line speed limit
(pty and loopback TCP); docs/protocol.md quotes its output.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.device.client import LedControllerClient
from pipeline.device.server import start_virtual_controller
from pipeline.physics.rig import load_rig

CASES = (("mini", 16), ("kang2018", 32))
REPEATS = 200


def main() -> None:
    for rig_name, n in CASES:
        rig = load_rig(rig_name)
        pats = np.random.default_rng(0).integers(0, 256, (n, rig.num_leds), dtype=np.uint8)
        for port in (None, 0):
            handle = start_virtual_controller(rig, port=port)
            with handle, LedControllerClient.open(handle.url) as c:
                t = time.perf_counter()
                c.upload_and_verify(pats)
                upload = time.perf_counter() - t
                t = time.perf_counter()
                for k in range(REPEATS):
                    c.show(k % n)
                show = (time.perf_counter() - t) / REPEATS
                t = time.perf_counter()
                for k in range(REPEATS):
                    c.set_leds([k], [255])
                olat = (time.perf_counter() - t) / REPEATS
            line = "pty" if port is None else "tcp"
            print(f"{rig_name:9s} {line}: upload_and_verify {n} x {rig.num_leds} B "
                  f"{upload * 1e3:.1f} ms, SHOW round trip {show * 1e3:.2f} ms, "
                  f"SET_LEDS (1 LED) {olat * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
