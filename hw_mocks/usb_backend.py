"""A fake pyusb backend (`usb.backend.IBackend`) presenting the USB devices of a referee's box.

Devices carry real descriptor bytes (device, configuration with interface association, class-
specific UVC / CDC descriptors, endpoints, UTF-16 string descriptors); the backend parses them the
way libusb does, so `usb.core.find(backend=FakeUsbBackend(...))` and `usb.util.get_string` work
unchanged. A device can be disconnected (every call then fails with ENODEV, like libusb's
LIBUSB_ERROR_NO_DEVICE), reconnected, and reset (`resets` counts them; a reset clears `hung`).
"""

from __future__ import annotations

import errno
import struct
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Callable, Iterator

import usb.backend
import usb.core
import usb.util

SPEED_FULL = usb.util.SPEED_FULL
SPEED_HIGH = usb.util.SPEED_HIGH
SPEED_SUPER = usb.util.SPEED_SUPER


# --------------------------------------------------------------------------- descriptor bytes
def device_descriptor(
    vid: int, pid: int, *, bcd_usb: int, cls: tuple[int, int, int] = (0xEF, 0x02, 0x01), bcd_device: int = 0x0100,
    max_packet0: int = 64, strings: tuple[int, int, int] = (1, 2, 3), n_configs: int = 1,
) -> bytes:
    return struct.pack("<BBHBBBBHHHBBBB", 18, 1, bcd_usb, *cls, max_packet0, vid, pid, bcd_device, *strings, n_configs)


def interface(number: int, alt: int, n_ep: int, cls: int, sub: int, proto: int, i_str: int = 0) -> bytes:
    return struct.pack("<BBBBBBBBB", 9, 4, number, alt, n_ep, cls, sub, proto, i_str)


def endpoint(address: int, attributes: int, max_packet: int, interval: int = 0) -> bytes:
    return struct.pack("<BBBBHB", 7, 5, address, attributes, max_packet, interval)


def iad(first: int, count: int, cls: int, sub: int, proto: int, i_str: int = 0) -> bytes:
    return struct.pack("<BBBBBBBB", 8, 0x0B, first, count, cls, sub, proto, i_str)


def config_descriptor(body: bytes, n_interfaces: int, value: int = 1, attributes: int = 0x80, max_power: int = 250) -> bytes:
    return struct.pack("<BBHBBBBB", 9, 2, 9 + len(body), n_interfaces, value, 0, attributes, max_power) + body


def uvc_config(usb3: bool) -> bytes:
    """A UVC 1.5 camera: VideoControl (interrupt EP) + VideoStreaming (bulk EP)."""
    vc_header = struct.pack("<BBBHHIBB", 13, 0x24, 0x01, 0x0150, 13, 48_000_000, 1, 1)
    ss_companion = struct.pack("<BBBBH", 6, 0x30, 15, 0, 0) if usb3 else b""
    body = (
        iad(0, 2, 0x0E, 0x03, 0x00, 2)
        + interface(0, 0, 1, 0x0E, 0x01, 0x01, 2)  # VideoControl
        + vc_header
        + endpoint(0x83, 0x03, 16, 8)
        + interface(1, 0, 1, 0x0E, 0x02, 0x01)  # VideoStreaming
        + struct.pack("<BBBBHBBBBBBBB", 14, 0x24, 0x01, 1, 0, 0x81, 0, 1, 0, 0, 0, 1, 0)  # VS input header
        + endpoint(0x81, 0x02, 1024 if usb3 else 512)
        + ss_companion
    )
    return config_descriptor(body, 2)


def cdc_acm_config() -> bytes:
    """A CDC-ACM serial port (what MicroPython / TinyUSB present on an RP2040)."""
    body = (
        iad(0, 2, 0x02, 0x02, 0x00)
        + interface(0, 0, 1, 0x02, 0x02, 0x00, 4)  # Communications, ACM
        + struct.pack("<BBBH", 5, 0x24, 0x00, 0x0120)  # header functional
        + struct.pack("<BBBBB", 5, 0x24, 0x01, 0x00, 1)  # call management
        + struct.pack("<BBBB", 4, 0x24, 0x02, 0x02)  # ACM
        + struct.pack("<BBBBB", 5, 0x24, 0x06, 0, 1)  # union
        + endpoint(0x82, 0x03, 8, 16)
        + interface(1, 0, 2, 0x0A, 0x00, 0x00)  # CDC data
        + endpoint(0x02, 0x02, 64)
        + endpoint(0x81, 0x02, 64)
    )
    return config_descriptor(body, 2, max_power=50)


def u3v_config() -> bytes:
    """USB3 Vision: control, event and streaming interfaces of class 0xEF subclass 0x05."""
    body = (
        iad(0, 3, 0xEF, 0x05, 0x00)
        + interface(0, 0, 2, 0xEF, 0x05, 0x00)
        + endpoint(0x01, 0x02, 1024)
        + endpoint(0x81, 0x02, 1024)
        + interface(1, 0, 1, 0xEF, 0x05, 0x01)
        + endpoint(0x82, 0x02, 1024)
        + interface(2, 0, 1, 0xEF, 0x05, 0x02)
        + endpoint(0x83, 0x02, 1024)
    )
    return config_descriptor(body, 3, max_power=112)


# --------------------------------------------------------------------------- devices
@dataclass
class FakeUsbDevice:
    bus: int
    address: int
    port_numbers: tuple[int, ...]
    speed: int
    device: bytes
    config: bytes
    strings: dict[int, str] = field(default_factory=dict)
    connected: bool = True
    hung: bool = False  # a camera that stopped streaming; a port reset clears it
    resets: int = 0
    on_reset: Callable[["FakeUsbDevice"], None] | None = None

    def disconnect(self) -> None:
        self.connected = False

    def reconnect(self, address: int | None = None) -> None:
        self.connected = True
        if address is not None:  # the host assigns a new address on re-enumeration
            self.address = address

    @property
    def port_path(self) -> str:
        return f"{self.bus}-{'.'.join(map(str, self.port_numbers))}"


def uvc_camera(bus: int = 2, address: int = 3, ports: tuple[int, ...] = (1,), *, usb3: bool = True,
               vid: int = 0x046D, pid: int = 0x0893, serial: str = "CAM0001", product: str = "Courtside UVC Camera") -> FakeUsbDevice:
    dev = device_descriptor(vid, pid, bcd_usb=0x0320 if usb3 else 0x0200, max_packet0=9 if usb3 else 64)
    return FakeUsbDevice(bus, address, ports, SPEED_SUPER if usb3 else SPEED_HIGH, dev, uvc_config(usb3),
                         {1: "Courtside Optics", 2: product, 3: serial})


def button_box(bus: int = 1, address: int = 5, ports: tuple[int, ...] = (3,), *, serial: str = "E6614C311B4C2A2B") -> FakeUsbDevice:
    dev = device_descriptor(0x2E8A, 0x0005, bcd_usb=0x0200, bcd_device=0x0100)
    return FakeUsbDevice(bus, address, ports, SPEED_FULL, dev, cdc_acm_config(),
                         {1: "MicroPython", 2: "Board in FS mode", 3: serial, 4: "Board CDC"})


def u3v_camera(bus: int = 2, address: int = 4, ports: tuple[int, ...] = (2,), *, serial: str = "U3V0001") -> FakeUsbDevice:
    dev = device_descriptor(0x2676, 0xBA02, bcd_usb=0x0300, max_packet0=9)
    return FakeUsbDevice(bus, address, ports, SPEED_SUPER, dev, u3v_config(), {1: "Courtside Vision", 2: "U3V Camera", 3: serial})


# --------------------------------------------------------------------------- parsing (as libusb)
_DEV_FIELDS = ("bLength", "bDescriptorType", "bcdUSB", "bDeviceClass", "bDeviceSubClass", "bDeviceProtocol",
               "bMaxPacketSize0", "idVendor", "idProduct", "bcdDevice", "iManufacturer", "iProduct",
               "iSerialNumber", "bNumConfigurations")
_CFG_FIELDS = ("bLength", "bDescriptorType", "wTotalLength", "bNumInterfaces", "bConfigurationValue",
               "iConfiguration", "bmAttributes", "bMaxPower")
_INTF_FIELDS = ("bLength", "bDescriptorType", "bInterfaceNumber", "bAlternateSetting", "bNumEndpoints",
                "bInterfaceClass", "bInterfaceSubClass", "bInterfaceProtocol", "iInterface")
_EP_FIELDS = ("bLength", "bDescriptorType", "bEndpointAddress", "bmAttributes", "wMaxPacketSize", "bInterval")


def _parse_config(raw: bytes) -> SimpleNamespace:
    cfg = SimpleNamespace(**dict(zip(_CFG_FIELDS, struct.unpack_from("<BBHBBBBB", raw))), extra_descriptors=[])
    interfaces: list[list[SimpleNamespace]] = []  # [interface index][alt index]
    owner: Any = cfg  # class-specific bytes belong to the descriptor before them
    pos = raw[0]
    while pos < len(raw):
        length, dtype = raw[pos], raw[pos + 1]
        chunk = raw[pos : pos + length]
        if dtype == 4:
            intf = SimpleNamespace(**dict(zip(_INTF_FIELDS, struct.unpack("<BBBBBBBBB", chunk))), extra_descriptors=[], endpoints=[])
            if not interfaces or interfaces[-1][0].bInterfaceNumber != intf.bInterfaceNumber:
                interfaces.append([])
            interfaces[-1].append(intf)
            owner = intf
        elif dtype == 5:
            ep = SimpleNamespace(**dict(zip(_EP_FIELDS, struct.unpack("<BBBBHB", chunk))), bRefresh=0, bSynchAddress=0, extra_descriptors=[])
            interfaces[-1][-1].endpoints.append(ep)
            owner = ep
        else:
            owner.extra_descriptors.extend(chunk)
        pos += length
    cfg.interfaces = interfaces
    return cfg


def _no_device() -> usb.core.USBError:
    return usb.core.USBError("No such device (it may have been disconnected)", -4, errno.ENODEV)


class FakeUsbBackend(usb.backend.IBackend):
    """Pass as `backend=` to usb.core.find / drivers.usb functions."""

    def __init__(self, *devices: FakeUsbDevice) -> None:
        self.devices = list(devices)
        self.calls: list[str] = []

    def add(self, dev: FakeUsbDevice) -> FakeUsbDevice:
        self.devices.append(dev)
        return dev

    @staticmethod
    def _check(dev: FakeUsbDevice) -> None:
        if not dev.connected:
            raise _no_device()

    def enumerate_devices(self) -> Iterator[FakeUsbDevice]:
        return iter([d for d in self.devices if d.connected])

    def get_parent(self, dev: FakeUsbDevice) -> None:
        return None

    def get_device_descriptor(self, dev: FakeUsbDevice) -> SimpleNamespace:
        desc = SimpleNamespace(**dict(zip(_DEV_FIELDS, struct.unpack("<BBHBBBBHHHBBBB", dev.device))))
        desc.bus, desc.address, desc.speed = dev.bus, dev.address, dev.speed
        desc.port_number = dev.port_numbers[-1]
        desc.port_numbers = dev.port_numbers
        return desc

    def get_configuration_descriptor(self, dev: FakeUsbDevice, config: int) -> SimpleNamespace:
        if config != 0:
            raise IndexError("configuration index out of range")
        return _parse_config(dev.config)

    def get_interface_descriptor(self, dev: FakeUsbDevice, intf: int, alt: int, config: int) -> SimpleNamespace:
        return self.get_configuration_descriptor(dev, config).interfaces[intf][alt]

    def get_endpoint_descriptor(self, dev: FakeUsbDevice, ep: int, intf: int, alt: int, config: int) -> SimpleNamespace:
        return self.get_interface_descriptor(dev, intf, alt, config).endpoints[ep]

    def open_device(self, dev: FakeUsbDevice) -> FakeUsbDevice:
        self._check(dev)
        self.calls.append("open")
        return dev

    def close_device(self, dev_handle: FakeUsbDevice) -> None:
        self.calls.append("close")

    def set_configuration(self, dev_handle: FakeUsbDevice, config_value: int) -> None:
        self._check(dev_handle)

    def get_configuration(self, dev_handle: FakeUsbDevice) -> int:
        self._check(dev_handle)
        return 1

    def set_interface_altsetting(self, dev_handle: FakeUsbDevice, intf: int, altsetting: int) -> None:
        self._check(dev_handle)

    def claim_interface(self, dev_handle: FakeUsbDevice, intf: int) -> None:
        self._check(dev_handle)

    def release_interface(self, dev_handle: FakeUsbDevice, intf: int) -> None:
        pass

    def is_kernel_driver_active(self, dev_handle: FakeUsbDevice, intf: int) -> bool:
        self._check(dev_handle)
        return True  # uvcvideo / cdc_acm own these interfaces

    def detach_kernel_driver(self, dev_handle: FakeUsbDevice, intf: int) -> None:
        self._check(dev_handle)

    def attach_kernel_driver(self, dev_handle: FakeUsbDevice, intf: int) -> None:
        self._check(dev_handle)

    def ctrl_transfer(self, dev_handle: FakeUsbDevice, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
                      data: Any, timeout: int) -> int:
        self._check(dev_handle)
        self.calls.append(f"ctrl {bmRequestType:#04x} {bRequest} {wValue:#06x}")
        if bmRequestType & 0x80 and bRequest == 0x06:  # GET_DESCRIPTOR
            dtype, index = wValue >> 8, wValue & 0xFF
            if dtype == 1:
                payload = dev_handle.device
            elif dtype == 2:
                payload = dev_handle.config
            elif dtype == 3 and index == 0:
                payload = struct.pack("<BBH", 4, 3, 0x0409)  # LANGID: English (US)
            elif dtype == 3 and index in dev_handle.strings:
                text = dev_handle.strings[index].encode("utf-16-le")
                payload = bytes((2 + len(text), 3)) + text
            else:
                raise usb.core.USBError("Pipe error", -9, errno.EPIPE)  # a STALL, as real devices answer
            n = min(len(payload), len(data))
            data[:n] = type(data)(data.typecode, payload[:n]) if hasattr(data, "typecode") else payload[:n]
            return n
        raise usb.core.USBError("Pipe error", -9, errno.EPIPE)

    def clear_halt(self, dev_handle: FakeUsbDevice, ep: int) -> None:
        self._check(dev_handle)

    def reset_device(self, dev_handle: FakeUsbDevice) -> None:
        self._check(dev_handle)
        self.calls.append("reset")
        dev_handle.resets += 1
        dev_handle.hung = False
        if dev_handle.on_reset is not None:
            dev_handle.on_reset(dev_handle)
