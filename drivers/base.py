"""The one Camera interface every driver (V4L2, Aravis, mock) implements.

A driver implements the `_`-prefixed hooks; range checking, read-back and drop accounting live
here once so every driver reports them the same way.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from appliance.errors import CourtsideError, EXIT_UNAVAILABLE

CONTROL_NAMES = ("exposure_us", "gain_db", "frame_rate_hz")


# --------------------------------------------------------------------------- errors
class CameraError(CourtsideError):
    exit_code = EXIT_UNAVAILABLE


class CameraUnavailable(CameraError):
    """The camera cannot be opened (missing, busy, no permission, unsupported format)."""


class CameraLost(CameraError):
    """The camera went away while open (unplugged, powered off, cable pulled)."""


class FrameTimeout(CameraError):
    """No frame arrived within the timeout; the camera may still be there."""


class ControlOutOfRange(CameraError):
    """A control value outside what the device accepts; carries the allowed range."""

    def __init__(self, name: str, value: float, allowed: "ControlRange") -> None:
        super().__init__(
            f"{name}={value:g} is out of range for this camera",
            hint=f"allowed {allowed.minimum:g}..{allowed.maximum:g} {allowed.unit}".rstrip(),
        )
        self.name = name
        self.value = value
        self.allowed = allowed


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class ControlRange:
    minimum: float
    maximum: float
    step: float = 0.0  # 0: continuous
    unit: str = ""

    def contains(self, value: float) -> bool:
        eps = 1e-9 * max(1.0, abs(self.maximum))
        return self.minimum - eps <= value <= self.maximum + eps


# Formats whose luma can be viewed without a copy.
GRAY_FORMATS = ("GREY", "Mono8")


@dataclass(slots=True)
class Frame:
    """One frame as the sensor gave it.

    `data` is the native buffer: (h, w) uint8 for GREY/Mono8; (h, 2w) uint8 for YUYV/UYVY;
    (3h/2, w) uint8 for NV12; (h, w, 3) for RGB/BGR. `gray` is a cheap view (or conversion) of it.
    `t_ns` is the sensor timestamp of mid-exposure on CLOCK_MONOTONIC, never the arrival time.
    """

    data: np.ndarray
    seq: int
    t_ns: int
    exposure_us: float
    gain_db: float
    pixel_format: str = "GREY"
    width: int = 0
    height: int = 0
    field: str | None = None  # "top"/"bottom" for a split interlaced field, else None
    # dataclasses.field: the `field` attribute above shadows the bare name inside this class body
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.width or not self.height:
            g = self.gray
            self.height, self.width = int(g.shape[0]), int(g.shape[1])

    @property
    def gray(self) -> np.ndarray:
        fmt = self.pixel_format
        d = self.data
        if fmt in GRAY_FORMATS or d.ndim == 2 and fmt not in ("YUYV", "UYVY", "NV12"):
            return d
        if fmt == "YUYV":
            return d[:, 0::2]
        if fmt == "UYVY":
            return d[:, 1::2]
        if fmt == "NV12":
            return d[: (d.shape[0] * 2) // 3]
        if fmt in ("RGB", "RGB8"):
            return (d[..., 0] * 0.299 + d[..., 1] * 0.587 + d[..., 2] * 0.114).astype(np.uint8)
        if fmt in ("BGR", "BGR8"):
            return (d[..., 2] * 0.299 + d[..., 1] * 0.587 + d[..., 0] * 0.114).astype(np.uint8)
        raise ValueError(f"no gray view for pixel format {fmt}")


@dataclass
class CameraStats:
    frames_delivered: int = 0
    frames_dropped: int = 0  # from sequence gaps and incomplete buffers
    errors: int = 0
    last_seq: int | None = None
    last_t_ns: int | None = None
    fps: float = 0.0  # measured over the last second of sensor timestamps
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CameraInfo:
    driver: str
    name: str
    model: str = ""
    serial: str = ""
    address: str = ""
    width: int = 0
    height: int = 0
    pixel_format: str = ""
    interlaced: str | None = None  # field order, e.g. "top_first", or None for progressive


# --------------------------------------------------------------------------- interface
class Controls:
    """get/set/bounds for the standard controls; `set` returns the value the device applied."""

    def __init__(self, camera: "Camera") -> None:
        self._camera = camera

    def names(self) -> tuple[str, ...]:
        return CONTROL_NAMES

    def bounds(self, name: str) -> ControlRange:
        self._check_name(name)
        return self._camera._control_bounds(name)

    def get(self, name: str) -> float:
        self._check_name(name)
        return self._camera._control_get(name)

    def set(self, name: str, value: float) -> float:
        self._check_name(name)
        allowed = self._camera._control_bounds(name)
        if not allowed.contains(float(value)):
            raise ControlOutOfRange(name, float(value), allowed)
        self._camera._control_set(name, float(value))
        return self._camera._control_get(name)

    def snapshot(self) -> dict[str, float]:
        return {n: self.get(n) for n in CONTROL_NAMES}

    @staticmethod
    def _check_name(name: str) -> None:
        if name not in CONTROL_NAMES:
            raise KeyError(f"unknown control {name!r}; known: {', '.join(CONTROL_NAMES)}")


class Camera(ABC):
    """Lifecycle: open() → start() → read()… → stop() → close(). Also a context manager."""

    driver: str = "base"

    def __init__(self, name: str) -> None:
        self.name = name
        self._stats = CameraStats()
        self._stats_lock = threading.Lock()
        self._fps_window: list[int] = []

    # -- lifecycle
    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def start(self) -> None: ...

    @abstractmethod
    def stop(self) -> None: ...

    @abstractmethod
    def read(self, timeout_s: float = 1.0) -> Frame:
        """The next frame; raises FrameTimeout, CameraLost."""

    @abstractmethod
    def info(self) -> CameraInfo: ...

    # -- controls (drivers implement the hooks)
    @property
    def controls(self) -> Controls:
        return Controls(self)

    @abstractmethod
    def _control_bounds(self, name: str) -> ControlRange: ...

    @abstractmethod
    def _control_get(self, name: str) -> float: ...

    @abstractmethod
    def _control_set(self, name: str, value: float) -> None: ...

    # -- stats
    def stats(self) -> CameraStats:
        with self._stats_lock:
            s = self._stats
            return CameraStats(
                s.frames_delivered, s.frames_dropped, s.errors, s.last_seq, s.last_t_ns, s.fps, dict(s.extra)
            )

    def _account(self, seq: int, t_ns: int) -> None:
        """Count a delivered frame; a gap in `seq` counts as dropped frames."""
        with self._stats_lock:
            s = self._stats
            if s.last_seq is not None and seq > s.last_seq + 1:
                s.frames_dropped += seq - s.last_seq - 1
            s.frames_delivered += 1
            s.last_seq = seq
            s.last_t_ns = t_ns
            w = self._fps_window
            w.append(t_ns)
            while w and t_ns - w[0] > 1_000_000_000:
                w.pop(0)
            if len(w) >= 2 and w[-1] > w[0]:
                s.fps = (len(w) - 1) * 1e9 / (w[-1] - w[0])

    def _account_drop(self, n: int = 1) -> None:
        with self._stats_lock:
            self._stats.frames_dropped += n

    def _account_error(self) -> None:
        with self._stats_lock:
            self._stats.errors += 1

    def _reset_sequence(self) -> None:
        """After a reopen the device restarts its sequence numbers."""
        with self._stats_lock:
            self._stats.last_seq = None
            self._fps_window.clear()

    # -- conveniences
    def __iter__(self) -> Iterator[Frame]:
        while True:
            yield self.read()

    def __enter__(self) -> "Camera":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        finally:
            self.close()


def monotonic_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)
