"""The LED controller: wire protocol, host client, and a virtual controller (docs/protocol.md)."""

from pipeline.device.client import DeviceInfo, DeviceStatus, LedControllerClient
from pipeline.device.server import VirtualControllerHandle, serve_controller, start_virtual_controller
from pipeline.device.virtual import Faults, VirtualLedController

__all__ = [
    "DeviceInfo",
    "DeviceStatus",
    "Faults",
    "LedControllerClient",
    "VirtualControllerHandle",
    "VirtualLedController",
    "serve_controller",
    "start_virtual_controller",
]
