"""V4L2 capture (USB/UVC cameras, SDI/HDMI capture cards) through raw ioctls on the kernel structs.

Lifecycle: `open()` (QUERYCAP, ENUM_FMT, S_FMT, S_PARM, QUERYCTRL) → `start()` (REQBUFS, QUERYBUF,
mmap, QBUF, STREAMON) → `read()` (select with timeout, DQBUF, re-QBUF) → `stop()` (STREAMOFF,
munmap, REQBUFS 0) → `close()`.

Buffers: `Frame.data` is a *view of a driver mmap buffer*, not a copy, so steady-state capture
allocates no pixel memory. A buffer is handed back to the kernel `retain` reads later (default 1:
a frame's data stays valid until the next `read()`); copy it (`frame.data.copy()`) to keep it
longer, or open with `copy=True` (what drivers.factory does unless asked for zero_copy: the
recorder queues frames). MJPEG (used only when a camera offers nothing else) is decoded into a new array.

Timestamps: the buffer timestamp (CLOCK_MONOTONIC) is moved to mid-exposure: + exposure/2 when the
driver flags it start-of-exposure (SOE), − exposure/2 when it stamps end-of-frame (EOF; readout
time unknown, add `readout_us` if the camera's is known). Sequence gaps count as dropped frames.

Controls: exposure_auto → manual (1), then exposure_time_absolute in 100 µs units (rounding is
logged and kept in `last_control_report`); `gain` or `analogue_gain`, whose units V4L2 does not
define, mapped linearly with `gain_db_per_unit`. Cameras apply a new value some frames later:
frames carry the value in effect assuming `control_latency_frames`, flagged `meta["settling"]`.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import glob
import logging
import mmap
import os
import select
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from appliance.log import log_event
from drivers import v4l2_ioctl as k
from drivers.base import (
    Camera,
    CameraInfo,
    CameraLost,
    CameraUnavailable,
    ControlOutOfRange,
    ControlRange,
    Frame,
    FrameTimeout,
    monotonic_ns,
)

log = logging.getLogger("courtside.drivers.v4l2")

# Raw formats we can use without decoding, in order of preference; MJPEG only as a last resort.
PREFERRED_FORMATS = ("GREY", "YUYV", "UYVY", "NV12")
LOST_ERRNOS = (errno.ENODEV, errno.EIO, errno.ENXIO, errno.ESHUTDOWN)


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class FormatInfo:
    fourcc: str
    description: str
    compressed: bool
    sizes: tuple[tuple[int, int], ...]  # discrete sizes, or (min, max) corners of a stepwise range
    stepwise: bool = False


@dataclass
class ControlReport:
    """What the last control write asked for and what the device took."""

    name: str
    requested: float
    applied: float
    device_value: int
    rounding: float = 0.0
    notes: list[str] = field(default_factory=list)


@dataclass
class _Ctrl:
    cid: int
    name: str
    minimum: int
    maximum: int
    step: int


def list_devices(pattern: str = "/dev/video*") -> list[str]:
    """Capture nodes by kernel name; stable names are under /dev/v4l/by-id/."""
    return sorted(glob.glob(pattern), key=lambda p: (len(p), p))


def stable_names() -> dict[str, str]:
    """Map /dev/videoN → its /dev/v4l/by-id/… name where udev made one."""
    out: dict[str, str] = {}
    for link in sorted(glob.glob("/dev/v4l/by-id/*")):
        out.setdefault(os.path.realpath(link), link)
    return out


class V4L2Camera(Camera):
    driver = "v4l2"

    def __init__(
        self,
        name: str,
        path: str,
        *,
        width: int = 0,
        height: int = 0,
        pixel_format: str = "auto",
        fps: float = 0.0,
        field_split: bool = False,
        buffers: int = 4,
        retain: int = 1,
        gain_db_per_unit: float = 0.1,
        control_latency_frames: int = 2,
        readout_us: float = 0.0,
        copy: bool = False,
    ) -> None:
        """width/height 0 keep the device's current size; fps 0 keeps its frame rate.

        copy=False: Frame.data views the driver buffer (valid for `retain` reads; zero-copy).
        copy=True: each Frame owns a copy and the buffer goes back to the kernel at once (for
        consumers that queue frames, like the recorder)."""
        super().__init__(name)
        if not 1 <= retain <= buffers - 2:
            raise ValueError("retain must leave at least two buffers queued")
        self.path = path
        self.want = (width, height, pixel_format, fps)
        self.field_split = field_split
        self.n_buffers = buffers
        self.retain = retain
        self.gain_db_per_unit = gain_db_per_unit
        self.control_latency_frames = control_latency_frames
        self.readout_ns = int(readout_us * 1000)
        self.copy = copy
        self.last_control_report: ControlReport | None = None
        self._fd: int | None = None
        self._cap = k.v4l2_capability()
        self._formats: list[FormatInfo] = []
        self._fmt = k.v4l2_format()
        self._fourcc = ""
        self._field = k.V4L2_FIELD_NONE
        self._fps = 0.0
        self._ctrls: dict[str, _Ctrl] = {}
        self._streaming = False
        self._maps: list[mmap.mmap] = []
        self._views: list[np.ndarray] = []
        self._field_views: list[tuple[np.ndarray, np.ndarray]] = []
        self._held: list[int] = []  # dequeued buffer indices still lent out as Frame.data
        self._pending: Frame | None = None  # the second field of a split frame
        self._dq = k.v4l2_buffer()
        self._q = k.v4l2_buffer()
        self._ctl = k.v4l2_control()
        self._ctl_lock = threading.Lock()  # the console may set controls while capture reads
        # (frame seq from which a value is in effect, exposure_us, gain_db): latency modelling
        self._in_effect: list[tuple[int, float, float]] = []
        self._last_dev_seq = -1
        self._warned_clock = False

    # ------------------------------------------------------------------ low level
    def _ioctl(self, request: int, arg: Any) -> Any:
        if self._fd is None:
            raise CameraUnavailable(f"{self.name}: camera is not open", hint="call open() first")
        try:
            return fcntl.ioctl(self._fd, request, arg)
        except OSError as exc:
            if exc.errno in LOST_ERRNOS:
                raise CameraLost(
                    f"{self.name}: {self.path} went away ({errno.errorcode.get(exc.errno or 0, exc.errno)} "
                    f"in {k.IOCTL_NAMES.get(request, hex(request))})",
                    hint="check the cable and power; courtside reopens it when the device comes back",
                ) from exc
            raise

    def _query_ctrl(self, cid: int) -> _Ctrl | None:
        q = k.v4l2_queryctrl(id=cid)
        try:
            self._ioctl(k.VIDIOC_QUERYCTRL, q)
        except OSError as exc:
            if exc.errno == errno.EINVAL:
                return None
            raise
        if q.flags & k.V4L2_CTRL_FLAG_DISABLED:
            return None
        return _Ctrl(cid, q.name.decode(errors="replace"), q.minimum, q.maximum, max(1, q.step))

    def _g_ctrl(self, cid: int) -> int:
        with self._ctl_lock:
            self._ctl.id = cid
            self._ctl.value = 0
            self._ioctl(k.VIDIOC_G_CTRL, self._ctl)
            return int(self._ctl.value)

    def _s_ctrl(self, cid: int, value: int) -> None:
        with self._ctl_lock:
            self._ctl.id = cid
            self._ctl.value = value
            self._ioctl(k.VIDIOC_S_CTRL, self._ctl)

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        if self._fd is not None:
            return
        try:
            self._fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK)
        except OSError as exc:
            raise self._open_error(exc) from None
        try:
            self._ioctl(k.VIDIOC_QUERYCAP, self._cap)
            caps = self._cap.device_caps if self._cap.capabilities & k.V4L2_CAP_DEVICE_CAPS else self._cap.capabilities
            if not caps & k.V4L2_CAP_VIDEO_CAPTURE or not caps & k.V4L2_CAP_STREAMING:
                raise CameraUnavailable(
                    f"{self.path} is not a streaming capture node",
                    hint="UVC cameras also create a metadata node; use the first /dev/video* of the camera "
                    "(see `courtside cameras list`)",
                )
            self._formats = self._enum_formats()
            self._set_format()
            self._set_fps(self.want[3])
            self._discover_controls()
        except BaseException:
            self._close_fd()
            raise
        self._reset_sequence()
        log_event(log, "v4l2_opened", camera=self.name, path=self.path, card=self._card(), fourcc=self._fourcc,
                  width=self.width, height=self.height, fps=self._fps, field=k.FIELD_ORDER.get(self._field, "none"))

    def _open_error(self, exc: OSError) -> CameraUnavailable:
        code = exc.errno
        if code in (errno.EACCES, errno.EPERM):
            return CameraUnavailable(
                f"{self.name}: permission denied opening {self.path}",
                hint="add the service user to the 'video' group (usermod -aG video USER) and log in again",
            )
        if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
            return CameraUnavailable(
                f"{self.name}: no device at {self.path}",
                hint="check the cable; `courtside cameras list` shows the cameras present and their stable names",
            )
        if code == errno.EBUSY:
            return CameraUnavailable(f"{self.name}: {self.path} is busy", hint="another program is using the camera")
        return CameraUnavailable(f"{self.name}: cannot open {self.path}: {exc.strerror}")

    def close(self) -> None:
        self.stop()
        self._close_fd()

    def _close_fd(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None

    def start(self) -> None:
        if self._streaming:
            return
        if self._fd is None:
            self.open()
        req = k.v4l2_requestbuffers(count=self.n_buffers, type=k.V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=k.V4L2_MEMORY_MMAP)
        self._ioctl(k.VIDIOC_REQBUFS, req)
        if req.count < self.retain + 2:
            raise CameraUnavailable(f"{self.name}: the driver gave only {req.count} buffers", hint="free memory or use a lower resolution")
        if req.count < self.n_buffers:  # drivers cap the count (often at 32, VIDEO_MAX_FRAME); it still works
            log_event(log, "v4l2_fewer_buffers", level=logging.WARNING, camera=self.name, requested=self.n_buffers,
                      granted=req.count, stall_margin_ms=round(req.count * 1000 / self._fps) if self._fps else None,
                      hint="capture may fall behind only this long before frames are lost")
        with self._stats_lock:
            self._stats.extra["buffers"] = int(req.count)
        pix = self._fmt.fmt.pix
        try:
            for i in range(req.count):
                b = k.v4l2_buffer(index=i, type=k.V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=k.V4L2_MEMORY_MMAP)
                self._ioctl(k.VIDIOC_QUERYBUF, b)
                m = mmap.mmap(self._fd, b.length, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE, offset=b.m.offset)
                self._maps.append(m)
                self._make_views(m, pix)
            for i in range(req.count):
                self._qbuf(i)
            self._ioctl(k.VIDIOC_STREAMON, ctypes.c_int(k.V4L2_BUF_TYPE_VIDEO_CAPTURE))
        except BaseException:
            self._release_buffers()
            raise
        self._streaming = True
        self._held.clear()
        self._pending = None
        self._last_dev_seq = -1
        self._reset_sequence()

    def _make_views(self, m: mmap.mmap, pix: k.v4l2_pix_format) -> None:
        """Precompute numpy views of one buffer so read() allocates no pixel memory."""
        w, h, bpl = pix.width, pix.height, pix.bytesperline
        raw = np.frombuffer(m, dtype=np.uint8)
        if self._fourcc == "MJPG":
            view = raw
        else:
            row_bytes = {"GREY": w, "YUYV": 2 * w, "UYVY": 2 * w, "NV12": w}[self._fourcc]
            rows = h * 3 // 2 if self._fourcc == "NV12" else h
            bpl = bpl or row_bytes
            view = np.lib.stride_tricks.as_strided(raw, shape=(rows, row_bytes), strides=(bpl, 1), writeable=False)
        self._views.append(view)
        if self._fourcc == "MJPG":
            return
        luma = view[:h] if self._fourcc == "NV12" else view
        if self._field in (k.V4L2_FIELD_SEQ_TB, k.V4L2_FIELD_SEQ_BT):
            self._field_views.append((luma[: h // 2], luma[h // 2 :]))
        else:
            self._field_views.append((luma[0::2], luma[1::2]))

    def _qbuf(self, index: int) -> None:
        q = self._q
        q.index = index
        q.type = k.V4L2_BUF_TYPE_VIDEO_CAPTURE
        q.memory = k.V4L2_MEMORY_MMAP
        self._ioctl(k.VIDIOC_QBUF, q)

    def stop(self) -> None:
        if self._streaming:
            self._streaming = False
            try:
                self._ioctl(k.VIDIOC_STREAMOFF, ctypes.c_int(k.V4L2_BUF_TYPE_VIDEO_CAPTURE))
            except (CameraLost, OSError):
                pass  # a vanished device is stopped anyway
        if self._maps:  # also after CameraLost, when streaming already ended
            self._release_buffers()

    def _release_buffers(self) -> None:
        self._views.clear()
        self._field_views.clear()
        self._held.clear()
        self._pending = None
        for m in self._maps:
            try:
                m.close()
            except BufferError:
                pass  # a Frame still views it; the mapping goes when that Frame does
        self._maps.clear()
        if self._fd is not None:
            try:
                self._ioctl(k.VIDIOC_REQBUFS, k.v4l2_requestbuffers(count=0, type=k.V4L2_BUF_TYPE_VIDEO_CAPTURE, memory=k.V4L2_MEMORY_MMAP))
            except (CameraLost, OSError):
                pass

    def reopen(self) -> None:
        """After CameraLost: drop everything and open and start again (raises CameraUnavailable while it is gone)."""
        self._streaming = False
        self._release_buffers_quietly()
        self._close_fd()
        self.open()
        self.start()

    def _release_buffers_quietly(self) -> None:
        fd, self._fd = self._fd, None  # no ioctls to a dead fd
        self._release_buffers()
        self._fd = fd

    # ------------------------------------------------------------------ formats
    def _enum_formats(self) -> list[FormatInfo]:
        out: list[FormatInfo] = []
        for index in range(64):
            desc = k.v4l2_fmtdesc(index=index, type=k.V4L2_BUF_TYPE_VIDEO_CAPTURE)
            try:
                self._ioctl(k.VIDIOC_ENUM_FMT, desc)
            except OSError as exc:
                if exc.errno == errno.EINVAL:
                    break
                raise
            code = desc.pixelformat
            out.append(
                FormatInfo(
                    k.fourcc_str(code),
                    desc.description.decode(errors="replace"),
                    bool(desc.flags & k.V4L2_FMT_FLAG_COMPRESSED),
                    *self._enum_sizes(code),
                )
            )
        return out

    def _enum_sizes(self, code: int) -> tuple[tuple[tuple[int, int], ...], bool]:
        sizes: list[tuple[int, int]] = []
        for index in range(256):
            fs = k.v4l2_frmsizeenum(index=index, pixel_format=code)
            try:
                self._ioctl(k.VIDIOC_ENUM_FRAMESIZES, fs)
            except OSError as exc:
                if exc.errno in (errno.EINVAL, errno.ENOTTY):
                    break
                raise
            if fs.type == k.V4L2_FRMSIZE_TYPE_DISCRETE:
                sizes.append((fs.u.discrete.width, fs.u.discrete.height))
            else:
                sw = fs.u.stepwise
                return ((sw.min_width, sw.min_height), (sw.max_width, sw.max_height)), True
        return tuple(sizes), False

    def formats(self) -> list[FormatInfo]:
        """What the device offers (after open)."""
        return list(self._formats)

    def frame_rates(self, fourcc: str | None = None, size: tuple[int, int] | None = None) -> list[float]:
        """Discrete frame rates for a format and size (current ones by default), highest first."""
        code = k.fourcc(fourcc or self._fourcc)
        w, h = size or (self.width, self.height)
        rates: list[float] = []
        for index in range(64):
            fi = k.v4l2_frmivalenum(index=index, pixel_format=code, width=w, height=h)
            try:
                self._ioctl(k.VIDIOC_ENUM_FRAMEINTERVALS, fi)
            except OSError as exc:
                if exc.errno in (errno.EINVAL, errno.ENOTTY):
                    break
                raise
            if fi.type == k.V4L2_FRMIVAL_TYPE_DISCRETE:
                d = fi.u.discrete
                rates.append(d.denominator / d.numerator)
            else:
                lo, hi = fi.u.stepwise.max, fi.u.stepwise.min  # longest interval = lowest rate
                rates += [lo.denominator / lo.numerator, hi.denominator / hi.numerator]
                break
        return sorted(set(rates), reverse=True)

    def _choose_fourcc(self, wanted: str) -> str:
        offered = [f.fourcc for f in self._formats]
        wanted = {"Mono8": "GREY", "MJPEG": "MJPG"}.get(wanted, wanted)
        if wanted != "auto":
            if wanted in offered and wanted in PREFERRED_FORMATS + ("MJPG",):
                return wanted
            raise CameraUnavailable(
                f"{self.name}: {self.path} does not offer pixel format {wanted}",
                hint=f"it offers {', '.join(offered) or 'nothing'}; set pixel_format to one of "
                f"{', '.join(f for f in offered if f in PREFERRED_FORMATS + ('MJPG',)) or 'them'} or 'auto'",
            )
        for f in PREFERRED_FORMATS:
            if f in offered:
                return f
        if "MJPG" in offered:
            return "MJPG"
        raise CameraUnavailable(
            f"{self.name}: {self.path} offers no pixel format courtside can use",
            hint=f"it offers {', '.join(offered) or 'nothing'}; supported: {', '.join(PREFERRED_FORMATS)}, MJPG",
        )

    def _set_format(self) -> None:
        width, height, wanted, _ = self.want
        cur = k.v4l2_format(type=k.V4L2_BUF_TYPE_VIDEO_CAPTURE)
        self._ioctl(k.VIDIOC_G_FMT, cur)
        current = k.fourcc_str(cur.fmt.pix.pixelformat)
        if not width or not height:
            width, height = cur.fmt.pix.width, cur.fmt.pix.height
            if wanted == "auto" and current in PREFERRED_FORMATS:
                wanted = current
        fourcc = self._choose_fourcc(wanted)
        fmt = k.v4l2_format(type=k.V4L2_BUF_TYPE_VIDEO_CAPTURE)
        pix = fmt.fmt.pix
        pix.width, pix.height, pix.pixelformat, pix.field = width, height, k.fourcc(fourcc), k.V4L2_FIELD_ANY
        try:
            self._ioctl(k.VIDIOC_S_FMT, fmt)
        except OSError as exc:
            if exc.errno == errno.EBUSY:
                raise CameraUnavailable(f"{self.name}: {self.path} is streaming to another program",
                                        hint="stop the other program using the camera") from None
            raise
        got = k.fourcc_str(pix.pixelformat)
        if got != fourcc or (pix.width, pix.height) != (width, height):
            sizes = next((f.sizes for f in self._formats if f.fourcc == fourcc), ())
            raise CameraUnavailable(
                f"{self.name}: {self.path} cannot deliver {width}x{height} {fourcc} (it gave {pix.width}x{pix.height} {got})",
                hint="sizes offered for " + fourcc + ": " + (", ".join(f"{w}x{h}" for w, h in sizes) or "none listed"),
            )
        self._fmt = fmt
        self._fourcc = fourcc
        self._field = pix.field
        if self.field_split and self._field not in k.FIELD_ORDER:
            log_event(log, "v4l2_field_split_ignored", level=logging.WARNING, camera=self.name, reason="progressive source")

    def _set_fps(self, fps: float) -> None:
        parm = k.v4l2_streamparm(type=k.V4L2_BUF_TYPE_VIDEO_CAPTURE)
        if fps > 0:
            tpf = parm.parm.capture.timeperframe
            tpf.numerator, tpf.denominator = 1000, int(round(fps * 1000))
            try:
                self._ioctl(k.VIDIOC_S_PARM, parm)
            except OSError as exc:
                if exc.errno not in (errno.EINVAL, errno.ENOTTY):
                    raise
        try:
            self._ioctl(k.VIDIOC_G_PARM, parm)
            tpf = parm.parm.capture.timeperframe
            self._fps = tpf.denominator / tpf.numerator if tpf.numerator else fps
        except OSError:
            self._fps = fps  # capture cards often follow the input signal and have no G_PARM
        if fps > 0 and abs(self._fps - fps) > 0.01 * fps:
            log_event(log, "v4l2_fps_differs", level=logging.WARNING, camera=self.name, requested=fps, applied=self._fps)

    # ------------------------------------------------------------------ controls
    def _discover_controls(self) -> None:
        self._ctrls.clear()
        for key, cid in (
            ("exposure_auto", k.V4L2_CID_EXPOSURE_AUTO),
            ("exposure", k.V4L2_CID_EXPOSURE_ABSOLUTE),
            ("gain", k.V4L2_CID_GAIN),
            ("analogue_gain", k.V4L2_CID_ANALOGUE_GAIN),
        ):
            c = self._query_ctrl(cid)
            if c is not None:
                self._ctrls[key] = c
        exp = self._exposure_us_now() if "exposure" in self._ctrls else 0.0
        self._in_effect = [(0, exp, self._gain_db_now())]

    def _gain_ctrl(self) -> _Ctrl | None:
        return self._ctrls.get("gain") or self._ctrls.get("analogue_gain")

    def _exposure_us_now(self) -> float:
        return self._g_ctrl(k.V4L2_CID_EXPOSURE_ABSOLUTE) * 100.0

    def _gain_db_now(self) -> float:
        g = self._gain_ctrl()
        return self._g_ctrl(g.cid) * self.gain_db_per_unit if g else 0.0

    def _missing(self, what: str) -> CameraUnavailable:
        return CameraUnavailable(f"{self.name}: {self.path} has no {what} control",
                                 hint="`courtside cameras probe` lists what this camera can set")

    def _control_bounds(self, name: str) -> ControlRange:
        if name == "exposure_us":
            c = self._ctrls.get("exposure")
            if c is None:
                raise self._missing("exposure_time_absolute")
            return ControlRange(c.minimum * 100.0, c.maximum * 100.0, c.step * 100.0, "µs")
        if name == "gain_db":
            g = self._gain_ctrl()
            if g is None:
                raise self._missing("gain")
            s = self.gain_db_per_unit
            return ControlRange(g.minimum * s, g.maximum * s, g.step * s, "dB")
        rates = self.frame_rates() if self._fd is not None else []
        if not rates:
            return ControlRange(self._fps, self._fps, 0.0, "Hz")
        return ControlRange(min(rates), max(rates), 0.0, "Hz")

    def _control_get(self, name: str) -> float:
        if name == "exposure_us":
            return self._exposure_us_now()
        if name == "gain_db":
            return self._gain_db_now()
        return self._fps

    def _control_set(self, name: str, value: float) -> None:
        if name == "frame_rate_hz":
            self._set_frame_rate(value)
            return
        if name == "exposure_us":
            c = self._ctrls["exposure"]
            units, scale = c, 100.0
            auto = self._ctrls.get("exposure_auto")
            if auto is not None:
                self._s_ctrl(auto.cid, k.V4L2_EXPOSURE_MANUAL)
        else:
            g = self._gain_ctrl()
            assert g is not None  # bounds() already raised if missing
            units, scale = g, self.gain_db_per_unit
        raw = int(round(value / scale / units.step)) * units.step
        raw = min(max(raw, units.minimum), units.maximum)
        try:
            self._s_ctrl(units.cid, raw)
        except OSError as exc:
            if exc.errno in (errno.EINVAL, errno.ERANGE):
                raise ControlOutOfRange(name, value, self._control_bounds(name)) from None
            raise
        device_value = self._g_ctrl(units.cid)  # read back what the device took
        applied = device_value * scale
        report = ControlReport(name, value, applied, device_value, rounding=applied - value)
        if device_value != raw:
            report.notes.append(f"device took {device_value} instead of {raw}")
        self.last_control_report = report
        self._note_change(name, applied)
        log_event(log, "v4l2_control_set", camera=self.name, control=name, requested=value, applied=applied,
                  rounding=round(applied - value, 6), device_value=device_value)

    def _note_change(self, name: str, applied: float) -> None:
        """Remember from which frame the new value is in effect (the camera's control latency)."""
        start = self._last_dev_seq + 1 + (self.control_latency_frames if self._streaming else 0)
        _, exp, gain = self._in_effect[-1]
        exp, gain = (applied, gain) if name == "exposure_us" else (exp, applied)
        self._in_effect = [e for e in self._in_effect if e[0] < start][-1:] + [(start, exp, gain)]

    def _set_frame_rate(self, fps: float) -> None:
        # Restarts the stream: call it from the thread that reads (exposure/gain are safe from any).
        was_streaming = self._streaming
        if was_streaming:  # drivers refuse S_PARM while streaming (EBUSY): stop, set, restart
            self.stop()
        self._set_fps(fps)
        self.last_control_report = ControlReport("frame_rate_hz", fps, self._fps, 0, rounding=self._fps - fps)
        if was_streaming:
            self.start()

    # ------------------------------------------------------------------ frames
    def read(self, timeout_s: float = 1.0) -> Frame:
        if self._pending is not None:
            frame, self._pending = self._pending, None
            self._account(frame.seq, frame.t_ns)
            return frame
        if not self._streaming:
            self.start()
        deadline = monotonic_ns() + int(timeout_s * 1e9)
        while True:
            b = self._dequeue(deadline, timeout_s)
            if b.flags & k.V4L2_BUF_FLAG_ERROR:  # corrupted: give it back; the seq gap counts the drop
                self._qbuf(b.index)
                self._account_error()
                continue
            break
        if self.copy:
            frame = self._deliver(b)  # copies the pixels (both fields when split)
            self._qbuf(b.index)
            return frame
        self._hold(b.index)
        return self._deliver(b)

    def _dequeue(self, deadline_ns: int, timeout_s: float) -> k.v4l2_buffer:
        b = self._dq
        while True:
            remaining = (deadline_ns - monotonic_ns()) / 1e9
            try:
                ready, _, _ = select.select((self._fd,), (), (), max(0.0, remaining))
            except OSError as exc:
                raise CameraLost(f"{self.name}: waiting on {self.path} failed: {exc.strerror}",
                                 hint="check the cable; courtside reopens the camera") from exc
            if ready:
                b.type = k.V4L2_BUF_TYPE_VIDEO_CAPTURE
                b.memory = k.V4L2_MEMORY_MMAP
                try:
                    self._ioctl(k.VIDIOC_DQBUF, b)
                    return b
                except CameraLost:
                    self._streaming = False
                    self._account_error()
                    raise
                except OSError as exc:
                    if exc.errno != errno.EAGAIN:
                        raise
            if monotonic_ns() >= deadline_ns:
                raise FrameTimeout(
                    f"{self.name}: no frame from {self.path} within {timeout_s:g} s",
                    hint="check the video signal / lighting; the camera is still open",
                )

    def _hold(self, index: int) -> None:
        held = self._held
        held.append(index)
        while len(held) > self.retain:
            self._qbuf(held.pop(0))

    def _values_for(self, dev_seq: int) -> tuple[float, float, bool]:
        eff = self._in_effect
        exp, gain, settling = eff[0][1], eff[0][2], False
        for start, e, g in eff:
            if dev_seq >= start:
                exp, gain = e, g
            else:
                settling = True
        if len(eff) > 1 and dev_seq >= eff[-1][0]:
            del eff[:-1]  # the newest value is in effect: forget older ones
        return exp, gain, settling

    def _deliver(self, b: k.v4l2_buffer) -> Frame:
        dev_seq = int(b.sequence)
        self._last_dev_seq = dev_seq
        exposure_us, gain_db, settling = self._values_for(dev_seq)
        ts_type = b.flags & k.V4L2_BUF_FLAG_TIMESTAMP_MASK
        if ts_type == k.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC:
            t_ns = b.timestamp.tv_sec * 1_000_000_000 + b.timestamp.tv_usec * 1000
            half_ns = int(exposure_us * 500)
            soe = (b.flags & k.V4L2_BUF_FLAG_TSTAMP_SRC_MASK) == k.V4L2_BUF_FLAG_TSTAMP_SRC_SOE
            t_first = t_ns + half_ns if soe else t_ns - half_ns - self.readout_ns  # mid-exposure
        else:
            if not self._warned_clock:
                log_event(log, "v4l2_no_monotonic_timestamps", level=logging.WARNING, camera=self.name)
                self._warned_clock = True
            t_first = monotonic_ns() - int(exposure_us * 500)
        meta: dict[str, Any] = {"settling": True} if settling else {}
        pix = self._fmt.fmt.pix
        fourcc = self._fourcc
        if fourcc == "MJPG":
            import cv2  # decoded only when the camera offers nothing else

            data = cv2.imdecode(self._views[b.index][: b.bytesused], cv2.IMREAD_GRAYSCALE)
            if data is None:
                self._account_drop(1)
                raise FrameTimeout(f"{self.name}: undecodable MJPEG frame", hint="the camera sent a corrupt frame")
            frame = Frame(data, dev_seq, t_first, exposure_us, gain_db, "GREY", pix.width, pix.height, None, meta)
            self._account(dev_seq, t_first)
            return frame
        split = self.field_split and self._field in k.FIELD_ORDER and self._field != k.V4L2_FIELD_ALTERNATE
        if not split:
            field_name = None
            if self._field == k.V4L2_FIELD_ALTERNATE or b.field in (k.V4L2_FIELD_TOP, k.V4L2_FIELD_BOTTOM):
                field_name = "top" if b.field == k.V4L2_FIELD_TOP else "bottom"
            h = pix.height // 2 if self._field == k.V4L2_FIELD_ALTERNATE else pix.height
            view = self._views[b.index]
            frame = Frame(view.copy() if self.copy else view, dev_seq, t_first, exposure_us, gain_db, fourcc, pix.width, h, field_name, meta)
            self._account(dev_seq, t_first)
            return frame
        # Two fields exposed half a frame apart: each becomes its own half-height frame.
        field_ns = int(5e8 / self._fps) if self._fps else 0
        bottom_first = self._field in (k.V4L2_FIELD_INTERLACED_BT, k.V4L2_FIELD_SEQ_BT)
        soe = (b.flags & k.V4L2_BUF_FLAG_TSTAMP_SRC_MASK) == k.V4L2_BUF_FLAG_TSTAMP_SRC_SOE
        if ts_type == k.V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC and not soe:
            t_first -= field_ns  # an end-of-frame stamp closes the second field
        top, bottom = self._field_views[b.index]
        first, second = (bottom, top) if bottom_first else (top, bottom)
        if self.copy:
            first, second = first.copy(), second.copy()
        names = ("bottom", "top") if bottom_first else ("top", "bottom")
        fmt = "GREY" if fourcc == "NV12" else fourcc
        h = pix.height // 2
        f1 = Frame(first, 2 * dev_seq, t_first, exposure_us, gain_db, fmt, pix.width, h, names[0], meta)
        self._pending = Frame(second, 2 * dev_seq + 1, t_first + field_ns, exposure_us, gain_db, fmt, pix.width, h, names[1], dict(meta))
        self._account(f1.seq, f1.t_ns)
        return f1

    # ------------------------------------------------------------------ info
    @property
    def width(self) -> int:
        return int(self._fmt.fmt.pix.width)

    @property
    def height(self) -> int:
        return int(self._fmt.fmt.pix.height)

    @property
    def fps(self) -> float:
        return self._fps

    def _card(self) -> str:
        return self._cap.card.decode(errors="replace")

    def info(self) -> CameraInfo:
        return CameraInfo(
            driver=self.driver,
            name=self.name,
            model=f"{self._card()} ({self._cap.driver.decode(errors='replace')})",
            serial=self._cap.bus_info.decode(errors="replace"),
            address=self.path if os.path.realpath(self.path) == self.path else f"{self.path} -> {os.path.realpath(self.path)}",
            width=self.width,
            height=self.height,
            pixel_format=self._fourcc,
            interlaced=k.FIELD_ORDER.get(self._field),
        )

    def controls_available(self) -> dict[str, tuple[int, int, int]]:
        """Raw V4L2 controls found: key → (min, max, step) in device units."""
        return {key: (c.minimum, c.maximum, c.step) for key, c in self._ctrls.items()}


@dataclass(frozen=True)
class NodeInfo:
    path: str
    card: str
    driver: str
    bus_info: str
    capture: bool  # a streaming capture node (not a UVC metadata node)
    stable_name: str = ""


def query_node(path: str) -> NodeInfo:
    """QUERYCAP only (open, ask, close): for listing without touching the format or controls."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
    except OSError as exc:
        raise V4L2Camera(path, path)._open_error(exc) from None
    cap = k.v4l2_capability()
    try:
        fcntl.ioctl(fd, k.VIDIOC_QUERYCAP, cap)
    except OSError as exc:
        raise CameraUnavailable(f"{path} is not a V4L2 device ({exc.strerror})") from None
    finally:
        os.close(fd)
    caps = cap.device_caps if cap.capabilities & k.V4L2_CAP_DEVICE_CAPS else cap.capabilities
    return NodeInfo(
        path,
        cap.card.decode(errors="replace"),
        cap.driver.decode(errors="replace"),
        cap.bus_info.decode(errors="replace"),
        bool(caps & k.V4L2_CAP_VIDEO_CAPTURE and caps & k.V4L2_CAP_STREAMING),
    )
