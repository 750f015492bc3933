"""The USB devices a referee's box cares about, through pyusb: cameras (UVC, USB3 Vision) and the
button box (CDC-ACM), with their negotiated speed, their /dev nodes (from sysfs) and a port reset
for a camera that stopped delivering frames.

Every function takes `backend=` (None: pyusb's libusb backend) so tests run on
hw_mocks/usb_backend.FakeUsbBackend, and `sysfs_root=` for the node mapping.
"""

from __future__ import annotations

import errno
import glob
import logging
import os
from dataclasses import dataclass
from typing import Any

import usb.core
import usb.util

from appliance.errors import HardwareUnavailable
from appliance.log import log_event

log = logging.getLogger("courtside.drivers.usb")

SYSFS_USB = "/sys/bus/usb/devices"
# The button box: an RP2040 running MicroPython (Raspberry Pi's vendor id).
BUTTON_BOX_IDS = frozenset({(0x2E8A, 0x0005), (0x2E8A, 0x000A)})

CLASS_CDC, SUBCLASS_ACM = 0x02, 0x02
CLASS_VIDEO = 0x0E
CLASS_MISC, SUBCLASS_U3V = 0xEF, 0x05

SPEEDS = {1: ("low", 1.5), 2: ("full", 12.0), 3: ("high", 480.0), 4: ("super", 5000.0), 5: ("super_plus", 10000.0)}
# Share of the raw bit rate a device can expect to move as payload (protocol overhead, other devices).
USABLE_SHARE = {"high": 0.6, "super": 0.7, "super_plus": 0.7}


class UsbDeviceGone(HardwareUnavailable):
    """The USB device is not (any more) on the bus."""


@dataclass(frozen=True)
class UsbDeviceInfo:
    kind: str  # "uvc" | "u3v" | "button_box" | "cdc_acm"
    vendor_id: int
    product_id: int
    manufacturer: str
    product: str
    serial: str
    bus: int
    address: int
    port_path: str  # sysfs name, e.g. "2-1.3"
    speed: str  # "low" | "full" | "high" | "super" | "super_plus" | "unknown"
    speed_mbps: float
    nodes: tuple[str, ...] = ()  # /dev/videoN, /dev/ttyACMN found in sysfs

    @property
    def usb_id(self) -> str:
        return f"{self.vendor_id:04x}:{self.product_id:04x}"

    def fits(self, width: int, height: int, fps: float, bytes_per_pixel: float = 2.0) -> bool:
        """Whether an uncompressed stream fits the negotiated link (YUYV: 2 bytes/pixel).

        1080p50 YUYV needs ~1.7 Gbit/s: only USB 3 carries it; on USB 2 use MJPEG or a lower mode.
        """
        need_mbps = width * height * bytes_per_pixel * fps * 8 / 1e6
        return need_mbps <= self.speed_mbps * USABLE_SHARE.get(self.speed, 0.5)


def classify(dev: Any) -> str | None:
    """The box's name for this device, from its ids and interface classes; None if not ours."""
    if (dev.idVendor, dev.idProduct) in BUTTON_BOX_IDS:
        return "button_box"
    kinds: set[str] = set()
    for cfg in dev:
        for intf in cfg:
            c, s = intf.bInterfaceClass, intf.bInterfaceSubClass
            if c == CLASS_VIDEO:
                kinds.add("uvc")
            elif c == CLASS_MISC and s == SUBCLASS_U3V:
                kinds.add("u3v")
            elif c == CLASS_CDC and s == SUBCLASS_ACM:
                kinds.add("cdc_acm")
    for kind in ("uvc", "u3v", "cdc_acm"):
        if kind in kinds:
            return kind
    return None


def _string(dev: Any, index: int) -> str:
    if not index:
        return ""
    try:
        return usb.util.get_string(dev, index) or ""
    except (usb.core.USBError, ValueError, NotImplementedError):
        return ""  # no permission to open the device, or the device stalls the request


def port_path(dev: Any) -> str:
    ports = getattr(dev, "port_numbers", None) or ()
    return f"{dev.bus}-{'.'.join(map(str, ports))}" if ports else f"{dev.bus}-0"


def sysfs_nodes(path: str, sysfs_root: str = SYSFS_USB) -> tuple[str, ...]:
    """/dev nodes the kernel bound to the interfaces of the device at sysfs name `path`."""
    base = os.path.join(sysfs_root, path)
    found: list[str] = []
    for pattern in (f"{path}:*/video4linux/video*", f"{path}:*/tty/ttyACM*", f"{path}:*/tty*/ttyACM*"):
        for entry in sorted(glob.glob(os.path.join(base, pattern))):
            node = "/dev/" + os.path.basename(entry)
            if node not in found:
                found.append(node)
    return tuple(sorted(found, key=lambda n: (len(n), n)))


def _find(backend: Any, **match: Any) -> list[Any]:
    try:
        return list(usb.core.find(find_all=True, backend=backend, **match))
    except usb.core.NoBackendError:
        raise HardwareUnavailable(
            "no USB backend: libusb is missing", hint="install libusb-1.0-0 (apt install libusb-1.0-0)"
        ) from None


def describe(dev: Any, kind: str, sysfs_root: str = SYSFS_USB) -> UsbDeviceInfo:
    speed, mbps = SPEEDS.get(dev.speed or 0, ("unknown", 0.0))
    path = port_path(dev)
    return UsbDeviceInfo(
        kind=kind,
        vendor_id=dev.idVendor,
        product_id=dev.idProduct,
        manufacturer=_string(dev, dev.iManufacturer),
        product=_string(dev, dev.iProduct),
        serial=_string(dev, dev.iSerialNumber),
        bus=dev.bus,
        address=dev.address,
        port_path=path,
        speed=speed,
        speed_mbps=mbps,
        nodes=sysfs_nodes(path, sysfs_root),
    )


def enumerate_devices(backend: Any = None, sysfs_root: str = SYSFS_USB) -> list[UsbDeviceInfo]:
    """The cameras and button boxes on the bus, in bus/port order."""
    out: list[UsbDeviceInfo] = []
    for dev in _find(backend):
        try:
            kind = classify(dev)
            if kind is not None:
                out.append(describe(dev, kind, sysfs_root))
        except usb.core.USBError as exc:  # unplugged while we looked: skip it
            log_event(log, "usb_device_skipped", level=logging.DEBUG, bus=dev.bus, address=dev.address, error=str(exc))
    return sorted(out, key=lambda d: (d.bus, d.port_path))


def find_device(where: str, backend: Any = None) -> Any:
    """A pyusb Device by sysfs port path ("2-1.3"), "bus:address" ("2:7") or "vid:pid" ("2e8a:0005")."""
    for dev in _find(backend):
        if where in (port_path(dev), f"{dev.bus}:{dev.address}", f"{dev.idVendor:04x}:{dev.idProduct:04x}"):
            return dev
    raise UsbDeviceGone(f"no USB device at {where}", hint="`courtside cameras list` shows the USB devices present")


def node_device(node: str, backend: Any = None, sysfs_root: str = SYSFS_USB) -> UsbDeviceInfo:
    """The USB device behind /dev/videoN or /dev/ttyACMN (for supervision: which port to reset)."""
    real = os.path.realpath(node)
    for info in enumerate_devices(backend, sysfs_root):
        if real in info.nodes or node in info.nodes:
            return info
    raise UsbDeviceGone(f"{node} is not a USB device courtside knows", hint="only USB cameras can be port-reset")


def reset_device(where: str, backend: Any = None) -> None:
    """Port-reset a hung USB camera (the kernel re-binds uvcvideo; the /dev node may come back renamed)."""
    dev = find_device(where, backend)
    try:
        dev.reset()
    except usb.core.USBError as exc:
        if exc.errno in (errno.ENODEV, errno.ENOENT) or exc.backend_error_code in (-4, -5):
            raise UsbDeviceGone(f"USB device {where} went away during the reset",
                                hint="check the cable; it will be picked up when it is back") from None
        if exc.errno in (errno.EACCES, errno.EPERM) or exc.backend_error_code == -3:
            raise HardwareUnavailable(f"no permission to reset USB device {where}",
                                      hint="run the service with the udev rule that grants it the camera's USB device") from None
        raise HardwareUnavailable(f"resetting USB device {where} failed: {exc}") from None
    finally:
        usb.util.dispose_resources(dev)
    log_event(log, "usb_reset", where=where, vid=f"{dev.idVendor:04x}", pid=f"{dev.idProduct:04x}")
