"""Transports that run a :class:`VirtualLedController` on a real thread: a pty or loopback TCP.

Over a pty the host opens the slave path (``handle.url``) as it would a USB serial adapter;
over TCP it opens ``socket://127.0.0.1:PORT``. Either way one thread reads the line, feeds
the controller, and writes its replies, exactly as the FPGA's UART would.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import time
from typing import TYPE_CHECKING

from pipeline.device.protocol import MAX_PAYLOAD
from pipeline.device.virtual import DEFAULT_SLOTS, FIRMWARE, VirtualLedController
from pipeline.errors import DeviceError

if TYPE_CHECKING:
    from pipeline.physics.rig import Rig

log = logging.getLogger(__name__)

POLL_S = 0.02  # how often the device thread wakes up when the line is idle
WRITE_TIMEOUT_S = 1.0  # a host that reads nothing for this long loses the rest of a reply
HAVE_PTY = hasattr(os, "openpty") and os.name == "posix"


class VirtualControllerHandle:
    """A running virtual controller: ``url`` to open, ``controller`` to inspect, ``stop()``."""

    def __init__(self, controller: VirtualLedController, url: str, transport: _Transport) -> None:
        self.controller = controller
        self.url = url
        self._transport = transport

    def stop(self) -> None:
        """Stop the device thread and close the line (a host still connected sees it vanish)."""
        self._transport.stop()

    @property
    def running(self) -> bool:
        return self._transport.thread.is_alive()

    def __enter__(self) -> VirtualControllerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class _Transport:
    url: str

    def __init__(self, controller: VirtualLedController) -> None:
        self.controller = controller
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run_safely, name="virtual-led-controller", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self.thread.is_alive() and threading.current_thread() is not self.thread:
            self.thread.join(timeout=5.0)
        self._close()

    def _run_safely(self) -> None:
        try:
            self._run()
        except Exception:  # the device dies; hosts see a line that stopped answering
            log.exception("virtual LED controller thread failed")

    def _reply(self, data: bytes | None) -> bytes:
        """The controller's answer to ``data`` (None: the line was idle)."""
        reply = self.controller.receive(data) if data is not None else self.controller.tick()
        if reply and self.controller.faults.reply_delay_s > 0:
            self._stop.wait(self.controller.faults.reply_delay_s)
        return reply

    def _run(self) -> None:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError


def _write_all(fd_or_sock: int | socket.socket, data: bytes, stop: threading.Event) -> None:
    """Write everything unless the peer stops reading for WRITE_TIMEOUT_S (then drop the rest)."""
    view = memoryview(data)
    deadline = time.monotonic() + WRITE_TIMEOUT_S
    while view and not stop.is_set() and time.monotonic() < deadline:
        _, writable, _ = select.select([], [fd_or_sock], [], POLL_S)
        if not writable:
            continue
        n = os.write(fd_or_sock, view) if isinstance(fd_or_sock, int) else fd_or_sock.send(view)
        view = view[n:]


class _PtyTransport(_Transport):
    """The device owns a pty master; the host opens the slave path like a serial port."""

    def __init__(self, controller: VirtualLedController) -> None:
        import tty  # POSIX only; serve_controller falls back to TCP elsewhere

        super().__init__(controller)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line discipline: a clean 8-bit line
        os.set_blocking(self.master, False)
        self.url = os.ttyname(self.slave)

    def _run(self) -> None:
        while not self._stop.is_set():
            readable, _, _ = select.select([self.master], [], [], POLL_S)
            data = None
            if readable:
                try:
                    data = os.read(self.master, 65536)
                except BlockingIOError:
                    continue
            reply = self._reply(data)
            if reply:
                _write_all(self.master, reply, self._stop)

    def _close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class _TcpTransport(_Transport):
    """Loopback TCP: one host at a time, as on a serial line; a new connection replaces the old."""

    def __init__(self, controller: VirtualLedController, port: int, host: str = "127.0.0.1") -> None:
        super().__init__(controller)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, port))
        except OSError as exc:
            self.listener.close()
            raise DeviceError(f"cannot serve the virtual LED controller on {host}:{port}: "
                              f"{exc.strerror}") from exc
        self.listener.listen(4)
        self.port = self.listener.getsockname()[1]
        self.url = f"socket://{host}:{self.port}"
        self.conn: socket.socket | None = None

    def _run(self) -> None:
        while not self._stop.is_set():
            watched = [self.listener] + ([self.conn] if self.conn else [])
            readable, _, _ = select.select(watched, [], [], POLL_S)
            if self.listener in readable:
                conn, peer = self.listener.accept()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                log.info("host connected from %s", peer)
                self._drop_conn()
                self.conn = conn
                continue
            data = None
            if self.conn is not None and self.conn in readable:
                try:
                    data = self.conn.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    self._drop_conn()
                    continue
            reply = self._reply(data)
            if reply and self.conn is not None:
                try:
                    _write_all(self.conn, reply, self._stop)
                except OSError:
                    self._drop_conn()

    def _drop_conn(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
            self.conn = None

    def _close(self) -> None:
        self._drop_conn()
        with contextlib.suppress(OSError):
            self.listener.close()


def serve_controller(controller: VirtualLedController, port: int | None = None,
                     host: str = "127.0.0.1") -> VirtualControllerHandle:
    """Run ``controller`` on a thread: over a pty (``port`` None) or TCP (``port`` 0 picks a free one).

    Where there are no ptys (Windows), ``port`` None serves on a free loopback TCP port instead.
    """
    transport: _Transport
    if port is None and HAVE_PTY:
        transport = _PtyTransport(controller)
    else:
        transport = _TcpTransport(controller, port or 0, host)
    transport.start()
    return VirtualControllerHandle(controller, transport.url, transport)


def start_virtual_controller(rig: Rig, port: int | None = None, *, slots: int = DEFAULT_SLOTS,
                             max_payload: int = MAX_PAYLOAD, seed: int = 0) -> VirtualControllerHandle:
    """A virtual controller with one LED per LED of ``rig``, served in-process (interface C)."""
    controller = VirtualLedController(rig.num_leds, slots=slots, firmware=f"{FIRMWARE} (rig {rig.name})",
                                      max_payload=max_payload, seed=seed)
    return serve_controller(controller, port)
