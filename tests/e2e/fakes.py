"""A small test camera for daemon tests that do not need the synthetic court (noise frames in real
time, unpluggable), so supervision is tested on its own."""

from __future__ import annotations

import threading
import time

import numpy as np

from drivers.base import Camera, CameraInfo, CameraLost, CameraUnavailable, ControlRange, Frame, FrameTimeout, monotonic_ns


class PluggableCamera(Camera):
    driver = "test"
    plugged = {}  # name -> bool, shared so a reopened instance sees the plug state

    def __init__(self, name: str, width: int = 160, height: int = 96, fps: float = 25.0) -> None:
        super().__init__(name)
        self.width, self.height = width, height
        self._ctl = {"exposure_us": 2000.0, "gain_db": 0.0, "frame_rate_hz": fps}
        self._seq = 0
        self._next = 0.0
        self._open = False
        self._rng = np.random.default_rng(1)
        PluggableCamera.plugged.setdefault(name, True)

    def open(self) -> None:
        if not PluggableCamera.plugged.get(self.name, True):
            raise CameraUnavailable(f"{self.name} not connected")
        self._open = True

    def close(self) -> None:
        self._open = False

    def start(self) -> None:
        self._next = time.monotonic()
        self._reset_sequence()

    def stop(self) -> None:
        pass

    def read(self, timeout_s: float = 1.0) -> Frame:
        if not PluggableCamera.plugged.get(self.name, True):
            raise CameraLost(f"{self.name} unplugged")
        delay = self._next - time.monotonic()
        if delay > timeout_s:
            time.sleep(timeout_s)
            raise FrameTimeout("no frame")
        if delay > 0:
            time.sleep(delay)
        self._next += 1.0 / self._ctl["frame_rate_hz"]
        self._seq += 1
        data = self._rng.integers(0, 255, (self.height, self.width), dtype=np.uint8)
        t = monotonic_ns()
        self._account(self._seq, t)
        return Frame(data, self._seq, t, self._ctl["exposure_us"], self._ctl["gain_db"])

    def info(self) -> CameraInfo:
        return CameraInfo("test", self.name, width=self.width, height=self.height, pixel_format="GREY")

    def _control_bounds(self, name: str) -> ControlRange:
        return {"exposure_us": ControlRange(10, 40000, 1, "us"), "gain_db": ControlRange(0, 24, 0.1, "dB"),
                "frame_rate_hz": ControlRange(1, 60, 1, "fps")}[name]

    def _control_get(self, name: str) -> float:
        return self._ctl[name]

    def _control_set(self, name: str, value: float) -> None:
        self._ctl[name] = value
