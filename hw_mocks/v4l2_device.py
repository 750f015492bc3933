"""A fake V4L2 capture device at the kernel boundary, for running the real driver without hardware.

Modelled on linuxpy's test `Hardware` class: `FakeV4L2` patches `os.open`/`os.close`,
`fcntl.ioctl`, `mmap.mmap`, `select.select`/`select.poll`, `glob.glob` and `os.path.realpath`
for the device paths it owns and passes everything else through. Each `FakeV4L2Device` decodes the
same ctypes structs the kernel would (drivers/v4l2_ioctl.py), keeps a log of the ioctls it served,
renders frames from a pluggable source into the driver's mmap buffers, honours exposure and gain,
rejects what a real driver rejects (EINVAL out of range, EBUSY on S_FMT/REQBUFS/S_PARM while
streaming) and can inject faults: unplug (ENODEV) and replug, EIO, stalls, sequence gaps, buffers
flagged ERROR.

Time is virtual by default (a frame is produced whenever the driver waits for one, stamped
`t0 + seq / fps`), so tests are fast and exact; `paced=True` produces frames on the wall clock.
"""

from __future__ import annotations

import ctypes
import errno
import fnmatch
import fcntl
import glob
import itertools
import mmap
import os
import select
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol
from unittest import mock

import numpy as np

from drivers import v4l2_ioctl as k

# --------------------------------------------------------------------------- frame sources


class FrameSource(Protocol):
    """Renders the scene's gray image at mid-exposure time `t_ns` with the given controls."""

    def __call__(self, t_ns: int, exposure_us: float, gain_db: float, height: int, width: int) -> np.ndarray: ...


class SyntheticPattern:
    """A gradient court with a bright ball crossing it; exposure and gain set brightness and blur.

    Brightness scales with exposure × gain (saturating); the ball is smeared along its motion over
    the exposure time, so a long shutter visibly blurs it.
    """

    def __init__(self, speed_px_s: float = 2000.0, radius_px: int = 12) -> None:
        self.speed_px_s = speed_px_s
        self.radius_px = radius_px
        self._bg: dict[tuple[int, int], np.ndarray] = {}

    def __call__(self, t_ns: int, exposure_us: float, gain_db: float, height: int, width: int) -> np.ndarray:
        bg = self._bg.get((height, width))
        if bg is None:
            ramp = np.linspace(40, 120, width, dtype=np.float32)[None, :]
            bg = np.broadcast_to(ramp, (height, width)).astype(np.float32)
            self._bg[(height, width)] = bg
        scale = min(4.0, (exposure_us / 2000.0) * 10 ** (gain_db / 20.0))
        img = np.multiply(bg, scale, dtype=np.float32)
        t_s = t_ns / 1e9
        span = max(1, width - 4 * self.radius_px)
        x0 = 2 * self.radius_px + (self.speed_px_s * t_s) % span
        blur_px = self.speed_px_s * exposure_us / 1e6
        y = height // 2
        r = self.radius_px
        x_lo = int(max(0, x0 - blur_px / 2 - r))
        x_hi = int(min(width, x0 + blur_px / 2 + r + 1))
        img[max(0, y - r) : y + r + 1, x_lo:x_hi] = 250.0 * min(1.0, scale)
        return np.clip(img, 0, 255).astype(np.uint8)


def world_source(world: Any) -> FrameSource:
    """Adapt the synthetic court world (hw_mocks.presets.make_world(...)) to a FrameSource."""

    def render(t_ns: int, exposure_us: float, gain_db: float, height: int, width: int) -> np.ndarray:
        img = np.asarray(world.render(t_ns=t_ns, exposure_us=exposure_us, gain_db=gain_db))
        if img.ndim == 3:
            img = img[..., 1]  # green ≈ luma; cheap
        if img.shape != (height, width):
            import cv2

            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        return img.astype(np.uint8, copy=False)

    return render


# --------------------------------------------------------------------------- device model
@dataclass
class FakeFormat:
    fourcc: str
    description: str
    sizes: list[tuple[int, int]]
    compressed: bool = False


@dataclass
class FakeControl:
    cid: int
    name: str
    minimum: int
    maximum: int
    step: int = 1
    default: int = 0
    value: int = 0  # what G_CTRL reports (the register)
    applied: int = 0  # what the sensor uses for the frame being exposed now
    menu: bool = False


def default_formats() -> list[FakeFormat]:
    sizes = [(1920, 1080), (1280, 720), (640, 480), (320, 240)]
    return [
        FakeFormat("YUYV", "YUYV 4:2:2", list(sizes)),
        FakeFormat("GREY", "8-bit Greyscale", list(sizes)),
        FakeFormat("UYVY", "UYVY 4:2:2", list(sizes)),
        FakeFormat("NV12", "Y/UV 4:2:0", list(sizes)),
        FakeFormat("MJPG", "Motion-JPEG", list(sizes), compressed=True),
    ]


@dataclass
class _Buffer:
    index: int
    length: int
    offset: int
    maps: list[mmap.mmap] = field(default_factory=list)
    state: str = "dequeued"  # dequeued | queued | done
    sequence: int = 0
    t_ns: int = 0
    bytesused: int = 0
    flags: int = 0
    field: int = k.V4L2_FIELD_NONE


_fd_counter = itertools.count(10_000)
_REAL = {
    "open": os.open,
    "close": os.close,
    "ioctl": fcntl.ioctl,
    "mmap": mmap.mmap,
    "select": select.select,
    "poll": select.poll,
    "glob": glob.glob,
    "realpath": os.path.realpath,
}


def _err(code: int) -> OSError:
    return OSError(code, os.strerror(code))


class FakeV4L2Device:
    """One capture node. Construct, hand to `FakeV4L2`, then drive faults from the test."""

    def __init__(
        self,
        path: str = "/dev/video0",
        *,
        aliases: tuple[str, ...] = (),
        card: str = "Courtside Fake Camera",
        driver: str = "uvcvideo",
        bus_info: str = "usb-0000:00:14.0-1",
        formats: list[FakeFormat] | None = None,
        frame_rates: tuple[float, ...] = (25.0, 30.0, 50.0, 60.0),
        interlaced: bool = False,
        source: FrameSource | None = None,
        timestamp_source: str = "eof",
        control_delay_frames: int = 2,
        exposure_range_100us: tuple[int, int] = (1, 5000),
        gain_range: tuple[int, int] = (0, 480),
        gain_control: str = "gain",
        paced: bool = False,
        access_denied: bool = False,
        record: bool = True,
    ) -> None:
        """`record=False` keeps no ioctl log or per-frame truth (for long runs and benchmarks)."""
        self.path = path
        self.aliases = aliases
        self.card = card
        self.driver = driver
        self.bus_info = bus_info
        self.formats = formats or default_formats()
        self.frame_rates = frame_rates
        self.interlaced = interlaced
        if interlaced:  # a 1080i50 capture card: full frames of two fields, 25 frames/s
            self.formats = [f for f in self.formats if not f.compressed]
            self.frame_rates = (25.0,)
        self.source: FrameSource = source or SyntheticPattern()
        self.timestamp_source = timestamp_source
        self.control_delay_frames = control_delay_frames
        self.paced = paced
        self.access_denied = access_denied
        self.record = record
        gain_cid = k.V4L2_CID_GAIN if gain_control == "gain" else k.V4L2_CID_ANALOGUE_GAIN
        self.controls: dict[int, FakeControl] = {
            k.V4L2_CID_EXPOSURE_AUTO: FakeControl(k.V4L2_CID_EXPOSURE_AUTO, "Auto Exposure", 0, 3, 1, 3, 3, 3, True),
            k.V4L2_CID_EXPOSURE_ABSOLUTE: FakeControl(
                k.V4L2_CID_EXPOSURE_ABSOLUTE, "Exposure Time, Absolute", *exposure_range_100us, 1, 156, 156, 156
            ),
            gain_cid: FakeControl(gain_cid, "Gain" if gain_control == "gain" else "Analogue Gain", *gain_range, 1, 0, 0, 0),
        }
        self._gain_cid = gain_cid
        fmt = self.formats[0]
        w, h = fmt.sizes[0]
        self.fmt = {"fourcc": fmt.fourcc, "width": w, "height": h}
        self.fps = self.frame_rates[-1] if not interlaced else 25.0
        self.lock = threading.RLock()
        self.log: list[tuple[str, dict[str, Any]]] = []
        self.truth: list[dict[str, Any]] = []  # per produced buffer: sequence, t_mid_ns, exposure_us, gain_db
        self.present = True
        self.generation = 0  # bumps on unplug: fds from an older generation are dead
        self._reset_stream_state()
        # fault injection
        self._eio = 0
        self._stall_until = 0.0  # time.monotonic() before which no frame comes
        self._gap = 0
        self._error_flags = 0

    # -- faults and helpers for tests
    def unplug(self) -> None:
        with self.lock:
            self.present = False
            self.generation += 1
            self._drop_buffers()
            self._reset_stream_state()

    def replug(self) -> None:
        with self.lock:
            self.present = True

    def inject_eio(self, n: int = 1) -> None:
        self._eio += n

    def inject_stall(self, seconds: float) -> None:
        """No frame comes for `seconds` of wall-clock time (the driver's select times out)."""
        self._stall_until = time.monotonic() + seconds

    def stalled(self) -> bool:
        return time.monotonic() < self._stall_until

    def inject_gap(self, frames: int) -> None:
        """The sensor skips `frames` sequence numbers (frames lost before the host saw them)."""
        self._gap += frames

    def inject_error_flag(self, n: int = 1) -> None:
        self._error_flags += n

    def ioctl_names(self) -> list[str]:
        return [name for name, _ in self.log]

    def gain_value(self) -> int:
        return self.controls[self._gain_cid].value

    # -- stream state
    def _reset_stream_state(self) -> None:
        self.streaming = False
        self.owner_fd: int | None = None
        self.buffers: list[_Buffer] = []
        self.queued: deque[int] = deque()
        self.done: deque[int] = deque()
        self.seq = 0
        self.t0_ns = 0
        self._pending_ctrl: list[tuple[int, int, int]] = []  # (apply at seq, cid, value)

    def _drop_buffers(self) -> None:
        self.buffers = []

    def _frame_bytes(self) -> tuple[int, int]:
        w, h, f = self.fmt["width"], self.fmt["height"], self.fmt["fourcc"]
        bpl = {"GREY": w, "YUYV": 2 * w, "UYVY": 2 * w, "NV12": w, "MJPG": 0}[f]
        size = {"GREY": w * h, "YUYV": 2 * w * h, "UYVY": 2 * w * h, "NV12": w * h * 3 // 2, "MJPG": w * h * 2}[f]
        return bpl, size

    def _field(self) -> int:
        return k.V4L2_FIELD_INTERLACED_TB if self.interlaced else k.V4L2_FIELD_NONE

    # -- frame production
    def _due(self) -> bool:
        """Whether a frame can be produced now (paced mode waits for the wall clock)."""
        if not self.paced:
            return True
        return time.clock_gettime_ns(time.CLOCK_MONOTONIC) >= self._t_mid(self.seq + self._gap) + self._half_exp_ns()

    def _half_exp_ns(self) -> int:
        return self.controls[k.V4L2_CID_EXPOSURE_ABSOLUTE].applied * 50_000

    def _t_mid(self, seq: int) -> int:
        return self.t0_ns + round(seq * 1e9 / self.fps)

    def produce(self) -> bool:
        """Fill the oldest queued buffer with the next frame; False if none is queued."""
        with self.lock:
            if not self.streaming or not self.queued:
                return False
            if self._gap:
                self.seq += self._gap
                self._gap = 0
            seq = self.seq
            self.seq += 1
            for item in [p for p in self._pending_ctrl if p[0] <= seq]:
                self.controls[item[1]].applied = item[2]
                self._pending_ctrl.remove(item)
            exp_units = self.controls[k.V4L2_CID_EXPOSURE_ABSOLUTE].applied
            exposure_us = exp_units * 100.0
            gain_db = self.controls[self._gain_cid].applied * 0.1
            t_mid = self._t_mid(seq)
            buf = self.buffers[self.queued.popleft()]
            self._render_into(buf, t_mid, exposure_us, gain_db)
            half = exp_units * 50_000
            # SOE stamps the first exposure's start; EOF the end of the frame (of its last field).
            last_field_ns = round(0.5e9 / self.fps) if self.interlaced else 0
            buf.t_ns = t_mid - half if self.timestamp_source == "soe" else t_mid + last_field_ns + half
            buf.sequence = seq
            buf.flags = 0
            if self._error_flags:
                self._error_flags -= 1
                buf.flags |= k.V4L2_BUF_FLAG_ERROR
            buf.state = "done"
            self.done.append(buf.index)
            if self.record:
                self.truth.append({"sequence": seq, "t_mid_ns": t_mid, "exposure_us": exposure_us, "gain_db": gain_db})
            return True

    def _render_into(self, buf: _Buffer, t_mid: int, exposure_us: float, gain_db: float) -> None:
        w, h, f = self.fmt["width"], self.fmt["height"], self.fmt["fourcc"]
        if self.interlaced:  # two fields exposed half a frame apart, woven line by line
            gray = np.empty((h, w), np.uint8)
            field_ns = round(0.5e9 / self.fps)
            gray[0::2] = self.source(t_mid, exposure_us, gain_db, h, w)[0::2]
            gray[1::2] = self.source(t_mid + field_ns, exposure_us, gain_db, h, w)[1::2]
        else:
            gray = self.source(t_mid, exposure_us, gain_db, h, w)
        maps = [m for m in buf.maps if not m.closed]
        if not maps:
            buf.bytesused = 0
            return
        target = np.frombuffer(maps[-1], np.uint8, count=buf.length)
        if f == "MJPG":
            import cv2

            ok, enc = cv2.imencode(".jpg", gray)
            data = enc.ravel()
            target[: data.size] = data
            buf.bytesused = int(data.size)
        else:
            bpl, size = self._frame_bytes()
            if f == "GREY":
                target[:size].reshape(h, w)[:] = gray
            elif f in ("YUYV", "UYVY"):
                img = target[:size].reshape(h, 2 * w)
                luma, chroma = (0, 1) if f == "YUYV" else (1, 0)
                img[:, luma::2] = gray
                img[:, chroma::2] = 128
            elif f == "NV12":
                target[: w * h].reshape(h, w)[:] = gray
                target[w * h : size] = 128
            buf.bytesused = size
        del target
        for m in maps[:-1]:  # the same buffer mapped twice shows the same bytes
            m[: buf.length] = maps[-1][: buf.length]

    # -- ioctl dispatch (called with the lock held)
    def handle_ioctl(self, fd_generation: int, fd: int, request: int, arg: Any) -> int:
        name = k.IOCTL_NAMES.get(request, hex(request))
        if not self.present or fd_generation != self.generation:
            self.log.append((name, {"errno": "ENODEV"}))
            raise _err(errno.ENODEV)
        handler = getattr(self, "_ioc_" + name, None)
        if handler is None:
            self.log.append((name, {"errno": "ENOTTY"}))
            raise _err(errno.ENOTTY)
        details: dict[str, Any] = {}
        if self.record:
            self.log.append((name, details))
        try:
            handler(fd, arg, details)
        except OSError as exc:
            details["errno"] = errno.errorcode.get(exc.errno or 0, exc.errno)
            raise
        return 0

    def _ioc_QUERYCAP(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        cap = k.v4l2_capability.from_buffer(arg)
        cap.driver = self.driver.encode()
        cap.card = self.card.encode()
        cap.bus_info = self.bus_info.encode()
        cap.version = (6 << 16) | (1 << 8)
        dev_caps = k.V4L2_CAP_VIDEO_CAPTURE | k.V4L2_CAP_STREAMING
        cap.device_caps = dev_caps
        cap.capabilities = dev_caps | k.V4L2_CAP_DEVICE_CAPS

    def _ioc_ENUM_FMT(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        desc = k.v4l2_fmtdesc.from_buffer(arg)
        d["index"] = desc.index
        if desc.type != k.V4L2_BUF_TYPE_VIDEO_CAPTURE or desc.index >= len(self.formats):
            raise _err(errno.EINVAL)
        f = self.formats[desc.index]
        desc.pixelformat = k.fourcc(f.fourcc)
        desc.description = f.description.encode()
        desc.flags = k.V4L2_FMT_FLAG_COMPRESSED if f.compressed else 0

    def _find_format(self, code: int) -> FakeFormat | None:
        return next((f for f in self.formats if k.fourcc(f.fourcc) == code), None)

    def _ioc_ENUM_FRAMESIZES(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        fs = k.v4l2_frmsizeenum.from_buffer(arg)
        f = self._find_format(fs.pixel_format)
        if f is None or fs.index >= len(f.sizes):
            raise _err(errno.EINVAL)
        fs.type = k.V4L2_FRMSIZE_TYPE_DISCRETE
        fs.u.discrete.width, fs.u.discrete.height = f.sizes[fs.index]

    def _ioc_ENUM_FRAMEINTERVALS(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        fi = k.v4l2_frmivalenum.from_buffer(arg)
        f = self._find_format(fi.pixel_format)
        if f is None or (fi.width, fi.height) not in f.sizes or fi.index >= len(self.frame_rates):
            raise _err(errno.EINVAL)
        fi.type = k.V4L2_FRMIVAL_TYPE_DISCRETE
        fps = sorted(self.frame_rates, reverse=True)[fi.index]  # shortest interval first, as UVC does
        fi.u.discrete.numerator, fi.u.discrete.denominator = _fract(fps)

    def _fill_pix(self, fmt: k.v4l2_format) -> None:
        bpl, size = self._frame_bytes()
        pix = fmt.fmt.pix
        pix.width, pix.height = self.fmt["width"], self.fmt["height"]
        pix.pixelformat = k.fourcc(self.fmt["fourcc"])
        pix.field = self._field()
        pix.bytesperline = bpl
        pix.sizeimage = size

    def _ioc_G_FMT(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        fmt = k.v4l2_format.from_buffer(arg)
        if fmt.type != k.V4L2_BUF_TYPE_VIDEO_CAPTURE:
            raise _err(errno.EINVAL)
        self._fill_pix(fmt)

    def _ioc_S_FMT(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        fmt = k.v4l2_format.from_buffer(arg)
        pix = fmt.fmt.pix
        d.update(fourcc=k.fourcc_str(pix.pixelformat), width=pix.width, height=pix.height)
        if fmt.type != k.V4L2_BUF_TYPE_VIDEO_CAPTURE:
            raise _err(errno.EINVAL)
        if self.streaming or self.buffers:
            raise _err(errno.EBUSY)
        # Like real drivers: an unknown pixel format falls back to the default, sizes snap to nearest.
        f = self._find_format(pix.pixelformat) or self.formats[0]
        w, h = min(f.sizes, key=lambda s: abs(s[0] - pix.width) + abs(s[1] - pix.height))
        self.fmt = {"fourcc": f.fourcc, "width": w, "height": h}
        self._fill_pix(fmt)

    def _ioc_G_PARM(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        parm = k.v4l2_streamparm.from_buffer(arg)
        if parm.type != k.V4L2_BUF_TYPE_VIDEO_CAPTURE:
            raise _err(errno.EINVAL)
        cap = parm.parm.capture
        cap.capability = k.V4L2_CAP_TIMEPERFRAME
        cap.timeperframe.numerator, cap.timeperframe.denominator = _fract(self.fps)

    def _ioc_S_PARM(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        parm = k.v4l2_streamparm.from_buffer(arg)
        tpf = parm.parm.capture.timeperframe
        d["fps"] = tpf.denominator / tpf.numerator if tpf.numerator else 0.0
        if parm.type != k.V4L2_BUF_TYPE_VIDEO_CAPTURE:
            raise _err(errno.EINVAL)
        if self.streaming:
            raise _err(errno.EBUSY)
        if tpf.numerator and tpf.denominator:
            want = tpf.denominator / tpf.numerator
            self.fps = min(self.frame_rates, key=lambda r: abs(r - want))
        self._ioc_G_PARM(fd, arg, {})

    def _ioc_QUERYCTRL(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        q = k.v4l2_queryctrl.from_buffer(arg)
        d["id"] = hex(q.id)
        c = self.controls.get(q.id)
        if c is None:
            raise _err(errno.EINVAL)
        q.type = 3 if c.menu else 1  # V4L2_CTRL_TYPE_MENU / INTEGER
        q.name = c.name.encode()
        q.minimum, q.maximum, q.step, q.default_value = c.minimum, c.maximum, c.step, c.default
        q.flags = 0

    def _ioc_G_CTRL(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        ctl = k.v4l2_control.from_buffer(arg)
        d["id"] = hex(ctl.id)
        c = self.controls.get(ctl.id)
        if c is None:
            raise _err(errno.EINVAL)
        ctl.value = c.value

    def _ioc_S_CTRL(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        ctl = k.v4l2_control.from_buffer(arg)
        d.update(id=hex(ctl.id), value=ctl.value)
        c = self.controls.get(ctl.id)
        if c is None:
            raise _err(errno.EINVAL)
        if not c.minimum <= ctl.value <= c.maximum:
            raise _err(errno.ERANGE if ctl.value > 2**30 else errno.EINVAL)
        if ctl.id == k.V4L2_CID_EXPOSURE_ABSOLUTE and self.controls[k.V4L2_CID_EXPOSURE_AUTO].value != 1:
            # uvcvideo: the absolute exposure is inactive while auto exposure is on
            raise _err(errno.EACCES)
        c.value = ctl.value
        if self.streaming and self.control_delay_frames:
            self._pending_ctrl.append((self.seq + self.control_delay_frames, ctl.id, ctl.value))
        else:
            c.applied = ctl.value

    def _ioc_REQBUFS(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        req = k.v4l2_requestbuffers.from_buffer(arg)
        d["count"] = req.count
        if req.type != k.V4L2_BUF_TYPE_VIDEO_CAPTURE or req.memory != k.V4L2_MEMORY_MMAP:
            raise _err(errno.EINVAL)
        if self.streaming or (self.owner_fd is not None and self.owner_fd != fd):
            raise _err(errno.EBUSY)
        self.queued.clear()
        self.done.clear()
        if req.count == 0:
            self.buffers = []
            self.owner_fd = None
            return
        _, size = self._frame_bytes()
        length = (size + mmap.PAGESIZE - 1) // mmap.PAGESIZE * mmap.PAGESIZE
        count = min(max(req.count, 2), 32)
        self.buffers = [_Buffer(i, length, i * length) for i in range(count)]
        self.owner_fd = fd
        req.count = count

    def _buffer_arg(self, arg: Any) -> tuple[k.v4l2_buffer, _Buffer]:
        b = k.v4l2_buffer.from_buffer(arg)
        if b.type != k.V4L2_BUF_TYPE_VIDEO_CAPTURE or b.memory != k.V4L2_MEMORY_MMAP or b.index >= len(self.buffers):
            raise _err(errno.EINVAL)
        return b, self.buffers[b.index]

    def _fill_buffer(self, b: k.v4l2_buffer, buf: _Buffer) -> None:
        b.length = buf.length
        b.m.offset = buf.offset
        b.bytesused = buf.bytesused
        b.sequence = buf.sequence
        b.field = self._field()
        tsrc = k.V4L2_BUF_FLAG_TSTAMP_SRC_SOE if self.timestamp_source == "soe" else k.V4L2_BUF_FLAG_TSTAMP_SRC_EOF
        b.flags = buf.flags | k.V4L2_BUF_FLAG_MAPPED | k.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | tsrc
        b.flags |= {"queued": k.V4L2_BUF_FLAG_QUEUED, "done": k.V4L2_BUF_FLAG_DONE}.get(buf.state, 0)
        b.timestamp.tv_sec, rem = divmod(buf.t_ns, 1_000_000_000)
        b.timestamp.tv_usec = rem // 1000

    def _ioc_QUERYBUF(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        b, buf = self._buffer_arg(arg)
        d["index"] = b.index
        self._fill_buffer(b, buf)

    def _ioc_QBUF(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        b, buf = self._buffer_arg(arg)
        d["index"] = b.index
        if fd != self.owner_fd or buf.state != "dequeued":
            raise _err(errno.EINVAL)
        buf.state = "queued"
        self.queued.append(buf.index)
        self._fill_buffer(b, buf)

    def _ioc_DQBUF(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        b = k.v4l2_buffer.from_buffer(arg)
        if fd != self.owner_fd or not self.streaming:
            raise _err(errno.EINVAL)
        if self._eio:
            self._eio -= 1
            raise _err(errno.EIO)
        if not self.done and self._due() and not self.stalled():
            self.produce()
        if not self.done:
            raise _err(errno.EAGAIN)
        buf = self.buffers[self.done.popleft()]
        buf.state = "dequeued"
        b.index = buf.index
        d["index"] = buf.index
        self._fill_buffer(b, buf)

    def _ioc_STREAMON(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        if fd != self.owner_fd or not self.buffers:
            raise _err(errno.EINVAL)
        if not self.streaming:
            self.streaming = True
            self.seq = 0
            self.t0_ns = time.clock_gettime_ns(time.CLOCK_MONOTONIC)

    def _ioc_STREAMOFF(self, fd: int, arg: Any, d: dict[str, Any]) -> None:
        if fd != self.owner_fd:
            raise _err(errno.EINVAL)
        self.streaming = False
        for buf in self.buffers:  # STREAMOFF returns every buffer to the application
            buf.state = "dequeued"
        self.queued.clear()
        self.done.clear()
        for _, cid, value in self._pending_ctrl:
            self.controls[cid].applied = value
        self._pending_ctrl.clear()

    # -- readiness for select/poll
    def readable(self, fd_generation: int) -> bool:
        with self.lock:
            if not self.present or fd_generation != self.generation:
                return True  # a vanished device polls as readable (POLLERR); the next ioctl fails
            if not self.streaming:
                return False
            if self.stalled():
                return False
            if not self.done and self._due():
                self.produce()
            return bool(self.done)

    def close_fd(self, fd: int) -> None:
        with self.lock:
            if fd == self.owner_fd:
                self.streaming = False
                self.owner_fd = None
                self.buffers = []
                self.queued.clear()
                self.done.clear()

    def mmap_buffer(self, fd_generation: int, length: int, offset: int) -> mmap.mmap:
        with self.lock:
            if not self.present or fd_generation != self.generation:
                raise _err(errno.ENODEV)
            for buf in self.buffers:
                if buf.offset == offset and length <= buf.length:
                    m = _REAL["mmap"](-1, buf.length)
                    buf.maps.append(m)
                    return m
            raise _err(errno.EINVAL)


def _fract(fps: float) -> tuple[int, int]:
    """Time per frame as the integer fraction V4L2 uses (1/25, 1001/30000, …)."""
    if abs(fps * 1001 / 1000 - round(fps * 1001 / 1000)) < 1e-6 and abs(fps - round(fps)) > 1e-6:
        return 1001, round(fps * 1001)
    return 1000, round(fps * 1000)


# --------------------------------------------------------------------------- interposer
class _FakePoll:
    def __init__(self, hw: "FakeV4L2") -> None:
        self._hw = hw
        self._fds: dict[int, int] = {}
        self._real = _REAL["poll"]()

    def register(self, fd: Any, eventmask: int = select.POLLIN | select.POLLPRI | select.POLLOUT) -> None:
        fd = fd if isinstance(fd, int) else fd.fileno()
        if fd in self._hw.fds:
            self._fds[fd] = eventmask
        else:
            self._real.register(fd, eventmask)

    def modify(self, fd: Any, eventmask: int) -> None:
        self.register(fd, eventmask)

    def unregister(self, fd: Any) -> None:
        fd = fd if isinstance(fd, int) else fd.fileno()
        if self._fds.pop(fd, None) is None:
            self._real.unregister(fd)

    def poll(self, timeout_ms: float | None = None) -> list[tuple[int, int]]:
        deadline = None if timeout_ms is None or timeout_ms < 0 else time.monotonic() + timeout_ms / 1000
        while True:
            ready = []
            for fd in self._fds:
                dev, gen = self._hw.fds[fd]
                if not dev.present or gen != dev.generation:
                    ready.append((fd, select.POLLERR | select.POLLHUP))
                elif dev.readable(gen):
                    ready.append((fd, select.POLLIN))
            if ready or (deadline is not None and time.monotonic() >= deadline):
                return ready
            time.sleep(self._hw.poll_step_s(deadline))


class FakeV4L2:
    """Context manager that makes the given fake devices appear under their paths.

    `with FakeV4L2(FakeV4L2Device("/dev/video0")) as hw: ...` — every os.open/ioctl/mmap/select
    on those paths and their fds goes to the fake; anything else reaches the real system.
    """

    def __init__(self, *devices: FakeV4L2Device) -> None:
        self.devices: dict[str, FakeV4L2Device] = {}
        for dev in devices:
            self.add(dev)
        self.fds: dict[int, tuple[FakeV4L2Device, int]] = {}
        self._patches: list[Any] = []

    def add(self, dev: FakeV4L2Device) -> FakeV4L2Device:
        for p in (dev.path, *dev.aliases):
            self.devices[p] = dev
        return dev

    def __getitem__(self, path: str) -> FakeV4L2Device:
        return self.devices[path]

    def __enter__(self) -> "FakeV4L2":
        targets: dict[str, Callable[..., Any]] = {
            "os.open": self._open,
            "os.close": self._close,
            "fcntl.ioctl": self._ioctl,
            "mmap.mmap": self._mmap,
            "select.select": self._select,
            "select.poll": lambda: _FakePoll(self),
            "glob.glob": self._glob,
            "os.path.realpath": self._realpath,
        }
        # new= (not side_effect=): a MagicMock would record every call and allocate per frame.
        self._patches = [mock.patch(t, new=f) for t, f in targets.items()]
        for p in self._patches:
            p.start()
        return self

    def __exit__(self, *exc: object) -> None:
        for p in reversed(self._patches):
            p.stop()
        self._patches = []

    # -- patched calls
    def _open(self, path: Any, flags: int, mode: int = 0o777, *, dir_fd: Any = None) -> int:
        dev = self.devices.get(os.fspath(path)) if isinstance(path, (str, os.PathLike)) else None
        if dev is None:
            return _REAL["open"](path, flags, mode, dir_fd=dir_fd)
        with dev.lock:
            if not dev.present:
                raise _err(errno.ENOENT)
            if dev.access_denied:
                raise _err(errno.EACCES)
            fd = next(_fd_counter)
            self.fds[fd] = (dev, dev.generation)
            dev.log.append(("open", {"path": os.fspath(path)}))
            return fd

    def _close(self, fd: int) -> None:
        entry = self.fds.pop(fd, None)
        if entry is None:
            return _REAL["close"](fd)
        dev, _ = entry
        dev.close_fd(fd)
        dev.log.append(("close", {}))
        return None

    def _ioctl(self, fd: Any, request: int, arg: Any = 0, mutate_flag: bool = True) -> Any:
        entry = self.fds.get(fd) if isinstance(fd, int) else None
        if entry is None:
            return _REAL["ioctl"](fd, request, arg, mutate_flag)
        dev, gen = entry
        with dev.lock:
            return dev.handle_ioctl(gen, fd, request & 0xFFFFFFFF, arg)

    def _mmap(self, fileno: int, length: int, *args: Any, **kwargs: Any) -> mmap.mmap:
        entry = self.fds.get(fileno)
        if entry is None:
            return _REAL["mmap"](fileno, length, *args, **kwargs)
        dev, gen = entry
        offset = kwargs.get("offset", args[-1] if len(args) >= 3 else 0)
        return dev.mmap_buffer(gen, length, offset)

    def poll_step_s(self, deadline: float | None) -> float:
        step = 0.001
        if deadline is not None:
            step = max(0.0, min(step, deadline - time.monotonic()))
        return step

    def _select(self, rlist: Any, wlist: Any, xlist: Any, timeout: float | None = None) -> Any:
        fds = [f if isinstance(f, int) else f.fileno() for f in rlist]
        fake = [f for f in fds if f in self.fds]
        if not fake:
            return _REAL["select"](rlist, wlist, xlist, timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        paced = any(self.fds[f][0].paced or self.fds[f][0].stalled() for f in fake)
        while True:
            ready = [f for f in fake if self.fds[f][0].readable(self.fds[f][1])]
            if ready:
                return ready, [], []
            # Virtual time: a frame that is not there now never comes, so time out at once.
            if not paced or (deadline is not None and time.monotonic() >= deadline):
                return [], [], []
            time.sleep(self.poll_step_s(deadline))

    def _glob(self, pattern: Any, *args: Any, **kwargs: Any) -> list[str]:
        text = os.fspath(pattern)
        if text.startswith("/dev/"):  # under the fake, /dev holds only the fake devices
            return sorted(p for p, d in self.devices.items() if d.present and fnmatch.fnmatch(p, text))
        return _REAL["glob"](pattern, *args, **kwargs)

    def _realpath(self, path: Any, *args: Any, **kwargs: Any) -> str:
        dev = self.devices.get(os.fspath(path)) if isinstance(path, (str, os.PathLike)) else None
        if dev is not None:
            return dev.path
        return _REAL["realpath"](path, *args, **kwargs)
