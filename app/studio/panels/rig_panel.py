"""Step 1, Rig: pick the rig, connect the LED controller (or the virtual rig), test LEDs."""

from __future__ import annotations

import errno
import logging
import time
from pathlib import Path

import numpy as np
from PySide6.QtCore import QTimer
from PySide6.QtWidgets import (
    QComboBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
)

from app.studio.errors import ErrorReport
from app.studio.panels.base import Panel
from app.studio.panels.device_picker import DevicePicker, serial_port_entries
from app.studio.parts import find
from app.studio.rig_kind import rig_kind_html
from app.studio.session_state import Step, StepState
from app.studio.virtual_rig import open_virtual_rig
from pipeline.errors import DeviceError
from widgets.led_layout_view import LedLayoutView

log = logging.getLogger("lumistage.studio.rig")

BUILTIN = ("mini", "kang2018-gt", "kang2018")
DEVICE_MODULES = ("pipeline.device", "pipeline.device.client", "pipeline.device.server")


# Why a port could not be opened, from the OS error under pyserial's: one plain phrase each.
PORT_FAILURES = {
    errno.ENOENT: "the port does not exist",
    errno.ENODEV: "the port does not exist",
    errno.EACCES: "permission denied (is your user in the dialout group?)",
    errno.EBUSY: "the port is busy (another program has it open)",
    errno.ECONNREFUSED: "nothing answers at that address (connection refused)",
    errno.EHOSTUNREACH: "the host cannot be reached",
    errno.ETIMEDOUT: "the connection timed out",
}


class ConnectError(DeviceError):
    """The connect job's error: one readable message, and ``note``, the step list's short line."""

    def __init__(self, message: str, note: str) -> None:
        super().__init__(message)
        self.note = note


def error_chain(exc: BaseException | None):
    """``exc`` and the exceptions it was raised from (pyserial wraps the OS's error)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def open_failure(url: str, exc: BaseException) -> ConnectError:
    """Why ``LedControllerClient.open`` failed, said once (its message repeats pyserial's errno
    text): the port could not be opened, the URL is not one, the controller did not answer, or
    it answered with something Lumistage cannot use (its own message says what)."""
    chain = list(error_chain(exc))
    os_errors = [e for e in chain if isinstance(e, OSError) and e.errno is not None]
    if os_errors:
        inner = os_errors[-1]
        why = PORT_FAILURES.get(inner.errno) or f"the port cannot be opened ({inner.strerror or inner})"
        return ConnectError(f"cannot open the LED controller at {url}: {why}", why)
    if any(isinstance(e, ValueError) for e in chain):
        why = "not a device URL (virtual, a serial port or socket://host:port)"
        return ConnectError(f"cannot open the LED controller at {url}: {why}", why)
    if any(isinstance(e, OSError) for e in chain[1:]):  # pyserial's error without an errno
        return ConnectError(str(exc), "the port cannot be opened")
    if "answer" in str(exc):  # the port opened, the handshake timed out
        return ConnectError(str(exc), "the controller did not answer")
    return ConnectError(str(exc), "the controller cannot be used — see the message above")


def open_device(token, rig, url: str):
    """Worker job: start the virtual rig's controller process when asked (app/studio/virtual_rig.py),
    open the client, read INFO/STATUS."""
    client_cls = find("LedControllerClient", DEVICE_MODULES, "Connecting to an LED controller")
    handle = client = None
    try:
        try:
            if url.strip().lower() == "virtual":  # its controller in a process of its own
                client, handle = open_virtual_rig(rig, client_cls)
                url = handle.url
            else:
                client = client_cls.open(url)
        except DeviceError as exc:
            raise open_failure(url, exc) from exc
        info = client.info()
        status = client.status()
    except BaseException:
        if client is not None:
            client.close()
        if handle is not None:
            handle.stop()
        raise
    if info.num_leds != rig.num_leds:
        client.close()
        if handle is not None:
            handle.stop()
        raise ConnectError(f"{url}: the controller drives {info.num_leds} LEDs but rig {rig.name!r} "
                           f"has {rig.num_leds}; pick the rig that matches the hardware",
                           "the controller does not match the rig")
    return client, handle, url, info, status


def leds_on_text(n: int) -> str:
    return f"{n} LED{'' if n == 1 else 's'} on"


class RigPanel(Panel):
    step = Step.RIG
    title = "1. Rig"
    help_text = ("Pick the rig that describes your light box, then <b>Connect</b> to its LED controller. "
                 "Pick <code>virtual</code> for the built-in virtual rig (no hardware), a serial port "
                 "found on this computer (<b>Refresh</b> looks again), or type any pyserial URL. "
                 "Use <b>Light LED</b> or <b>Show pattern</b> to check that the LEDs answer.")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        s = ctx.settings
        # rig
        self.rig_combo = QComboBox()
        self.rig_combo.setEditable(False)
        self.rig_combo.setSizeAdjustPolicy(QComboBox.SizeAdjustPolicy.AdjustToContents)  # a rig file's name
        for name in BUILTIN:
            self.rig_combo.addItem(name, name)
        self.rig_combo.setToolTip("Built-in rigs: mini (640 LEDs, fast on a CPU), kang2018-gt (2,560), "
                                  "kang2018 (10,240, the paper's box)")
        self.rig_browse = QPushButton("Rig file…")
        self.rig_browse.setToolTip("Load a rig definition file (format lumistage-rig)")
        self.rig_label = QLabel("")
        self.rig_label.setWordWrap(True)
        # device
        # the device: the virtual rig first, then the serial ports found (or any URL typed)
        self.device_picker = DevicePicker(ctx, "list serial ports", [("virtual", "virtual")],
                                          serial_port_entries,
                                          "virtual, a serial port (/dev/ttyUSB0, COM3) or any pyserial URL "
                                          "(socket://host:port)")
        self.device_picker.select(s.get("device_url"))
        self.url_edit = self.device_picker.combo.lineEdit()  # what is typed or chosen
        self.connect_button = QPushButton("Connect")
        self.connect_button.setToolTip("Open the controller and read its INFO and STATUS")
        self.disconnect_button = QPushButton("Disconnect")
        self.disconnect_button.setEnabled(False)
        self.refresh_button = QPushButton("Refresh status")
        self.refresh_button.setEnabled(False)
        self.info_text = QPlainTextEdit()
        self.info_text.setReadOnly(True)
        self.info_text.setMaximumHeight(150)
        self.info_text.setPlaceholderText("not connected")
        # tests
        self.led_spin = QSpinBox()
        self.led_spin.setToolTip("LED index in lumitexel order (click an LED in the picture to pick it)")
        self.value_spin = QSpinBox()
        self.value_spin.setRange(0, 255)
        self.value_spin.setValue(255)
        self.value_spin.setToolTip("PWM value 0..255")
        self.led_button = QPushButton("Light LED")
        self.led_button.setToolTip("Switch on only this LED (all others off)")
        self.pattern_spin = QSpinBox()
        self.pattern_spin.setRange(1, 1)
        self.pattern_button = QPushButton("Show pattern")
        self.pattern_button.setToolTip("Upload the loaded model's pattern to slot 0 and show it")
        self.off_button = QPushButton("All off")
        self.layout_view = LedLayoutView(title="what the LEDs show now: PWM / 255, black 0 → yellow 1")
        self.layout_view.clicked.connect(self.led_spin.setValue)
        self.hover_label = QLabel("hover an LED to see its index, board and value")
        self.hover_label.setWordWrap(True)

        rig_box = QGroupBox("Rig")
        rf = QHBoxLayout(rig_box)
        rf.addWidget(self.rig_combo)
        rf.addWidget(self.rig_browse)
        rf.addWidget(self.rig_label, 1)
        dev_box = QGroupBox("LED controller")
        df = QVBoxLayout(dev_box)
        row = QHBoxLayout()
        row.addWidget(QLabel("device"))
        row.addWidget(self.device_picker.combo, 1)
        row.addWidget(self.device_picker.refresh_button)
        row.addWidget(self.connect_button)
        row.addWidget(self.disconnect_button)
        row.addWidget(self.refresh_button)
        df.addLayout(row)
        df.addWidget(self.info_text)
        test_box = QGroupBox("Test the LEDs")
        tf = QFormLayout(test_box)
        r1 = QHBoxLayout()
        r1.addWidget(self.led_spin)
        r1.addWidget(QLabel("value"))
        r1.addWidget(self.value_spin)
        r1.addWidget(self.led_button)
        r1.addWidget(self.off_button)
        tf.addRow("LED", r1)
        r2 = QHBoxLayout()
        r2.addWidget(self.pattern_spin)
        r2.addWidget(self.pattern_button)
        r2.addStretch(1)
        tf.addRow("pattern", r2)
        top = QHBoxLayout()
        left = QVBoxLayout()
        left.addWidget(rig_box)
        left.addWidget(dev_box)
        left.addWidget(test_box)
        left.addStretch(1)
        top.addLayout(left, 1)
        right = QVBoxLayout()
        from pipeline.physics.layout_image import colormap
        from widgets.value_bar import ValueBar

        self.value_bar = ValueBar(colormap(np.linspace(0.0, 1.0, 256)), 0.0, 1.0, "PWM / 255")
        self.value_bar.setToolTip("The layout's colours: PWM / 255 from 0 (black) to 1 (yellow)")
        pic = QHBoxLayout()
        pic.addWidget(self.layout_view, 1)
        pic.addWidget(self.value_bar)
        right.addLayout(pic, 1)
        right.addWidget(self.hover_label)
        top.addLayout(right, 1)
        self.body.addLayout(top, 1)

        self.rig_combo.currentIndexChanged.connect(lambda _i: self.load_rig(self.rig_combo.currentData()))
        self.rig_browse.clicked.connect(self._browse_rig)
        self.connect_button.clicked.connect(self.connect_device)
        self.disconnect_button.clicked.connect(self.disconnect_device)
        self.refresh_button.clicked.connect(self.refresh_status)
        self.led_button.clicked.connect(self.light_led)
        self.pattern_button.clicked.connect(self.show_pattern)
        self.off_button.clicked.connect(self.all_off)
        self.layout_view.hovered.connect(self._hovered)
        self.state.model_changed.connect(self._model_changed)
        self.state.rig_requested.connect(self.use_rig)
        self.state.device_changed.connect(self._device_changed)
        # a virtual controller's LEDs can be watched live
        self.watch = QTimer(self)
        self.watch.setInterval(250)
        self.watch.timeout.connect(self._watch_leds)
        self._status_again = False
        self._device_changed(None)

    # -- rig ---------------------------------------------------------------------------
    def load_rig(self, name_or_path: str) -> None:
        from pipeline.physics.rig import load_rig

        if self.state.client is not None and self.state.rig is not None:
            self.disconnect_device()
        try:
            rig = load_rig(name_or_path)
        except Exception as exc:
            self.ctx.sink.report(exc, "Loading the rig")
            self.mark(StepState.ATTENTION, "the rig could not be loaded")
            return
        self.state.set_rig(rig)
        self.ctx.settings.set("rig", name_or_path)
        boards = ", ".join(f"{b.name} {b.num_leds}" if b.is_led_list else f"{b.name} {b.columns}x{b.rows}"
                           for b in rig.boards)
        self.rig_label.setText(f"{rig_kind_html(rig)}<br>{rig.num_leds} LEDs ({boards})")
        self.led_spin.setRange(0, rig.num_leds - 1)
        self.layout_view.set_rig(rig)
        log.info("rig %s loaded (%d LEDs)", rig.name, rig.num_leds)
        self.mark(StepState.ATTENTION, f"{rig.name} loaded — connect the controller")

    def select_rig(self, name_or_path: str) -> None:
        """Pick a built-in rig by name (or add and pick a rig file)."""
        index = self.rig_combo.findData(name_or_path)
        if index < 0:
            self.rig_combo.addItem(Path(name_or_path).name, name_or_path)
            index = self.rig_combo.count() - 1
        if index == self.rig_combo.currentIndex():
            self.load_rig(name_or_path)
        else:
            self.rig_combo.setCurrentIndex(index)

    def use_rig(self, name_or_path: str) -> None:
        """Switch to this rig (asked by another step) and reconnect to the device it was on: a
        virtual controller is started again for the new rig."""
        connected = self.state.client is not None
        self.select_rig(name_or_path)  # disconnects first
        if connected and self.state.rig is not None:
            self.connect_device()  # the device picker still names the device it was on

    def _browse_rig(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Rig file", "", "Rig files (*.json)")
        if path:
            self.select_rig(path)

    # -- device ------------------------------------------------------------------------
    def connect_device(self) -> None:
        if self.state.rig is None:
            self.ctx.sink.report_message(ErrorReport("Connect", "load a rig first"))
            return
        if self.state.client is not None:
            self.disconnect_device()
        url = self.device_picker.value() or "virtual"
        self.ctx.settings.set("device_url", url)
        self.connect_button.setEnabled(False)
        self.info_text.setPlainText(f"connecting to {url}…")
        self.mark(StepState.RUNNING, f"connecting to {url}")
        self.ctx.run("connect", open_device, self.state.rig, url,
                     on_return=self._connected, on_error=self._connect_failed,
                     on_finish=lambda: self.connect_button.setEnabled(True),
                     context=f"Connecting to {url}")

    def _connected(self, result) -> None:
        client, handle, url, info, status = result
        self.state.set_device(client, url, handle)
        self._show_info(info, status)
        where = "virtual rig" if handle is not None else url
        log.info("connected to %s: %s, %d LEDs", where, info.firmware, info.num_leds)
        self.mark(StepState.DONE, f"{self.state.rig.name} on {where}")

    def _connect_failed(self, exc: BaseException) -> None:
        # The message itself is in the error bar and the log; here only what to do about it.
        self.info_text.setPlainText("not connected — see the message above")
        self.mark(StepState.ATTENTION, getattr(exc, "note", "could not connect — see the message above"))

    def _show_info(self, info, status) -> None:
        if self.state.client is None:
            return  # a status read that finished after a disconnect
        shown = "none" if status.shown_slot is None else str(status.shown_slot)
        self.info_text.setPlainText(
            f"INFO   protocol {info.protocol_version}, firmware {info.firmware!r}, "
            f"{info.num_leds} LEDs, {info.slots} pattern slots\n"
            f"STATUS shown slot {shown}, {leds_on_text(status.leds_on)}, "
            f"uploaded slots {list(status.uploaded_slots) or 'none'}, errors {status.error_count} "
            f"(read {time.strftime('%H:%M:%S')})\n"
            f"device {'virtual rig on ' if self.state.virtual is not None else ''}{self.state.device_url}")
        if status.leds_on == 0 and self.state.virtual is None and self.state.rig is not None:
            self.layout_view.set_values(np.zeros(self.state.rig.num_leds))  # a real device: all off

    def disconnect_device(self) -> None:
        self.state.disconnect_device()
        self.info_text.setPlainText("not connected")
        if self.state.rig is not None:
            self.mark(StepState.ATTENTION, "not connected")

    def _device_changed(self, client) -> None:
        on = client is not None
        for w in (self.disconnect_button, self.refresh_button, self.led_button, self.off_button):
            w.setEnabled(on)
        self.pattern_button.setEnabled(on and self.state.model is not None)
        if on and self.state.virtual is not None:
            self.watch.start()
        else:
            self.watch.stop()

    def refresh_status(self) -> None:
        client = self.state.client
        if client is None:
            return
        if self.ctx.pool.busy("status"):
            self._status_again = True  # the LEDs changed during the read: read once more after it
            return

        def job(_token):
            return client.info(), client.status()

        self._status_again = False
        self.ctx.run("status", job, on_return=lambda r: self._show_info(*r),
                     on_error=lambda exc: self._status_failed(client, exc), report=False,
                     on_finish=self._status_read, context="Reading STATUS")

    def _status_failed(self, client, exc: BaseException) -> None:
        # a read that a disconnect (or a new connection) overtook says nothing about the device
        if self.state.client is client:
            self.ctx.sink.report(exc, "Reading STATUS", source="status")

    def _status_read(self) -> None:
        if self._status_again:
            QTimer.singleShot(0, self.refresh_status)  # after this worker has left the pool

    def showEvent(self, event) -> None:
        # Other steps (preview, upload, capture, calibration) drive the LEDs too: the STATUS
        # shown here is read again whenever the step is looked at (the client is thread-safe).
        super().showEvent(event)
        self.device_picker.refresh_once()  # the ports plugged in, listed in the background
        self._watch_leds(read_status=False)  # what the LEDs did while another step was shown
        self.refresh_status()

    # -- tests -------------------------------------------------------------------------
    def _device_job(self, name: str, fn, shown: np.ndarray | None) -> None:
        client = self.state.client
        if client is None:
            return

        def job(_token):
            fn(client)
            return client.status()

        def done(status) -> None:
            if shown is not None and self.state.virtual is None:
                self.layout_view.set_values(shown)  # a real device: show what was commanded
            self.refresh_status()

        self.ctx.run(name, job, on_return=done, context=name)

    def light_led(self) -> None:
        i, v = self.led_spin.value(), self.value_spin.value()
        shown = np.zeros(self.state.rig.num_leds)
        shown[i] = v / 255
        log.info("lighting LED %d at %d", i, v)
        self._device_job("light LED", lambda c: c.set_leds([i], [v]), shown)

    def all_off(self) -> None:
        self._device_job("all off", lambda c: c.all_off(), np.zeros(self.state.rig.num_leds))

    def show_pattern(self) -> None:
        model = self.state.model
        if model is None:
            return
        k = self.pattern_spin.value() - 1
        values = model.patterns_uint8()[k]
        log.info("showing pattern %d of %s", k + 1, Path(str(model.path)).name)

        def fn(c) -> None:
            c.upload_pattern(0, values)
            c.show(0)

        self.state.note_slot_written(0, values)
        self._device_job("show pattern", fn, values / 255.0)

    def _model_changed(self, model) -> None:
        if model is not None:
            self.pattern_spin.setRange(1, model.num_patterns)
        self.pattern_button.setEnabled(model is not None and self.state.client is not None)

    def _watch_leds(self, read_status: bool = True) -> None:
        virtual = self.state.virtual
        # hidden, the layout is not drawn again (a capture changes the LEDs every photograph:
        # redrawing 640-10,240 LEDs was a fifth of the GUI thread's work while capturing);
        # showEvent catches up
        if virtual is None or self.layout_view.rig is None or not self.isVisible():
            return
        state = virtual.controller.led_state()
        if self.layout_view.values is None or not np.array_equal(state, self.layout_view.values):
            self.layout_view.set_values(state)
            if read_status:
                self.refresh_status()  # the STATUS text follows the layout

    def _hovered(self, index: int) -> None:
        self.hover_label.setText(self.layout_view.describe(index) if index >= 0
                                 else "hover an LED to see its index, board and value")

    def shutdown(self) -> None:
        self.watch.stop()
