"""A simulated referee's box for `courtside cameras --sim`: a USB camera and an SDI capture card
behind the fake V4L2 boundary, showing the synthetic court world, plus the fake USB bus (with a
matching sysfs tree) holding that camera and the button box."""

from __future__ import annotations

import os
import shutil
import tempfile
from typing import Any

import numpy as np

from hw_mocks.usb_backend import FakeUsbBackend, button_box, uvc_camera
from hw_mocks.v4l2_device import FakeFormat, FakeV4L2, FakeV4L2Device, world_source

UVC_BY_ID = "/dev/v4l/by-id/usb-Courtside_Optics_Courtside_UVC_Camera_CAM0001-video-index0"
SDI_BY_ID = "/dev/v4l/by-path/pci-0000:03:00.0-video-index0"


_WORLDS: dict[tuple[str, int], Any] = {}  # built once per process: it takes a second or two


class LazyWorld:
    """Builds the court world on the first frame, then renders it."""

    def __init__(self, preset: str = "rally", seed: int = 1) -> None:
        self.preset, self.seed = preset, seed

    def __call__(self, t_ns: int, exposure_us: float, gain_db: float, height: int, width: int) -> np.ndarray:
        key = (self.preset, self.seed)
        if key not in _WORLDS:
            from hw_mocks.presets import make_world

            _WORLDS[key] = world_source(make_world(self.preset, self.seed, resolution="720p"))
        return _WORLDS[key](t_ns, exposure_us, gain_db, height, width)


class SimBox:
    """Context manager: `with SimBox() as box:` — /dev/video0 (UVC), /dev/video2 (1080i SDI card)."""

    def __init__(self, seed: int = 1, paced: bool = True) -> None:
        world = LazyWorld("rally", seed)
        sizes = [(1280, 720), (1920, 1080), (640, 480)]
        self.uvc = FakeV4L2Device(
            "/dev/video0", aliases=(UVC_BY_ID,), card="Courtside UVC Camera", driver="uvcvideo",
            bus_info="usb-0000:00:14.0-1",
            formats=[FakeFormat("YUYV", "YUYV 4:2:2", sizes), FakeFormat("MJPG", "Motion-JPEG", sizes, compressed=True)],
            source=world, paced=paced,
        )
        self.sdi = FakeV4L2Device(
            "/dev/video2", aliases=(SDI_BY_ID,), card="Courtside SDI Capture", driver="courtside_sdi",
            bus_info="PCI:0000:03:00.0", formats=[FakeFormat("UYVY", "UYVY 4:2:2", [(1920, 1080)])],
            interlaced=True, source=world, paced=paced, timestamp_source="eof",
        )
        self.v4l2 = FakeV4L2(self.uvc, self.sdi)
        self.usb = FakeUsbBackend(button_box(), uvc_camera())
        self.sysfs_root = ""

    def __enter__(self) -> "SimBox":
        self.sysfs_root = tempfile.mkdtemp(prefix="courtside-sim-sysfs-")
        os.makedirs(os.path.join(self.sysfs_root, "2-1", "2-1:1.0", "video4linux", "video0"))
        os.makedirs(os.path.join(self.sysfs_root, "1-3", "1-3:1.0", "tty", "ttyACM0"))
        self.v4l2.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.v4l2.__exit__(*exc)
        shutil.rmtree(self.sysfs_root, ignore_errors=True)
