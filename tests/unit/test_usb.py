"""drivers/usb.py through pyusb on the fake backend (hw_mocks/usb_backend.py)."""

from __future__ import annotations

import pytest
import usb.core
import usb.util

from drivers.usb import UsbDeviceGone, classify, enumerate_devices, find_device, node_device, reset_device, sysfs_nodes
from hw_mocks.usb_backend import FakeUsbBackend, FakeUsbDevice, button_box, device_descriptor, u3v_camera, uvc_camera


def keyboard() -> FakeUsbDevice:  # something on the bus the box does not care about (HID)
    from hw_mocks.usb_backend import config_descriptor, endpoint, interface

    cfg = config_descriptor(interface(0, 0, 1, 0x03, 0x01, 0x01) + endpoint(0x81, 0x03, 8, 10), 1)
    return FakeUsbDevice(1, 2, (1,), usb.util.SPEED_LOW, device_descriptor(0x046D, 0xC31C, bcd_usb=0x0110, cls=(0, 0, 0)), cfg)


@pytest.fixture
def sysfs(tmp_path):
    (tmp_path / "2-1" / "2-1:1.0" / "video4linux" / "video0").mkdir(parents=True)
    (tmp_path / "2-1" / "2-1:1.0" / "video4linux" / "video1").mkdir(parents=True)
    (tmp_path / "1-3" / "1-3:1.0" / "tty" / "ttyACM0").mkdir(parents=True)
    return str(tmp_path)


def test_pyusb_reads_the_real_descriptors_through_the_backend():
    be = FakeUsbBackend(uvc_camera(), button_box())
    cam = usb.core.find(backend=be, idVendor=0x046D)
    assert cam is not None and cam.bcdUSB == 0x0320 and cam.bDeviceClass == 0xEF
    cfg = cam.get_active_configuration()
    classes = [(i.bInterfaceNumber, i.bInterfaceClass, i.bInterfaceSubClass) for i in cfg]
    assert classes == [(0, 0x0E, 0x01), (1, 0x0E, 0x02)]
    vc = cfg[(0, 0)]
    assert list(vc.extra_descriptors[:3]) == [13, 0x24, 0x01]  # the UVC VC_HEADER, kept as libusb does
    assert cfg.extra_descriptors[:2] == [8, 0x0B]  # the interface association before it
    assert usb.util.get_string(cam, cam.iSerialNumber) == "CAM0001"
    box = usb.core.find(backend=be, idVendor=0x2E8A)
    assert box.product == "Board in FS mode" and box.serial_number == "E6614C311B4C2A2B"


def test_enumeration_classifies_and_maps_nodes_and_speed(sysfs):
    be = FakeUsbBackend(keyboard(), button_box(), uvc_camera(), u3v_camera(), uvc_camera(bus=1, address=7, ports=(4, 2), usb3=False, serial="CAM0002"))
    found = enumerate_devices(backend=be, sysfs_root=sysfs)
    assert [(d.kind, d.port_path, d.speed) for d in found] == [
        ("button_box", "1-3", "full"),
        ("uvc", "1-4.2", "high"),
        ("uvc", "2-1", "super"),
        ("u3v", "2-2", "super"),
    ]
    by_port = {d.port_path: d for d in found}
    assert by_port["2-1"].nodes == ("/dev/video0", "/dev/video1")
    assert by_port["1-3"].nodes == ("/dev/ttyACM0",)
    assert by_port["1-4.2"].nodes == ()
    assert by_port["2-1"].usb_id == "046d:0893" and by_port["2-1"].serial == "CAM0001"
    # USB 2 cannot carry 1080p50 YUYV; USB 3 can.
    assert by_port["2-1"].fits(1920, 1080, 50) and not by_port["1-4.2"].fits(1920, 1080, 50)
    assert by_port["1-4.2"].fits(640, 480, 30)


def test_classify_ignores_devices_that_are_not_ours():
    be = FakeUsbBackend(keyboard())
    assert classify(usb.core.find(backend=be)) is None
    assert enumerate_devices(backend=be) == []


def test_node_device_finds_the_port_behind_a_video_node(sysfs):
    be = FakeUsbBackend(button_box(), uvc_camera())
    assert node_device("/dev/video1", backend=be, sysfs_root=sysfs).port_path == "2-1"
    with pytest.raises(UsbDeviceGone):
        node_device("/dev/video9", backend=be, sysfs_root=sysfs)


def test_reset_clears_a_hung_camera_and_is_counted():
    cam = uvc_camera()
    cam.hung = True
    seen = []
    cam.on_reset = lambda d: seen.append(d.port_path)
    be = FakeUsbBackend(cam)
    reset_device("2-1", backend=be)
    assert cam.resets == 1 and not cam.hung and seen == ["2-1"]
    reset_device("2:3", backend=be)
    reset_device("046d:0893", backend=be)
    assert cam.resets == 3


def test_disconnect_hides_the_device_and_fails_its_calls():
    cam = uvc_camera()
    be = FakeUsbBackend(cam, button_box())
    dev = find_device("2-1", backend=be)
    cam.disconnect()
    assert [d.kind for d in enumerate_devices(backend=be)] == ["button_box"]
    with pytest.raises(UsbDeviceGone):
        reset_device("2-1", backend=be)
    with pytest.raises(usb.core.USBError) as err:
        dev.reset()  # a handle taken before the unplug fails like libusb's NO_DEVICE
    assert err.value.errno == 19
    cam.reconnect(address=9)
    assert find_device("2-1", backend=be).address == 9


def test_sysfs_nodes_without_sysfs(tmp_path):
    assert sysfs_nodes("3-1", str(tmp_path)) == ()
