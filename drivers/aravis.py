"""GigE Vision / USB3 Vision cameras through Aravis 0.8 (`gi.repository.Aravis`).

Threading (Aravis is not thread-safe): only the stream's push/pop may run off the owning thread.
The owning thread is the one that calls `start()` (usually the capture loop calling `read()`).
Control calls from any other thread while streaming are queued and run by `read()` between
frames; the `control-lost` signal (Aravis's heartbeat thread) only sets an event.

Buffers: a fixed pool of numpy arrays is handed to Aravis (`Aravis.Buffer.new(size, ptr)`), so a
frame costs no pixel allocation. Each Frame gets a fresh numpy view of its buffer; the buffer goes
back to the camera only once nothing references that view any more (the recorder may queue
frames and must not see them overwritten). Frames kept forever starve the pool: Aravis then
counts underruns and the missing frame ids count as drops. Size `n_buffers` above the
consumer's queue.

Gain: `gain_db` is the value of the camera's gain feature. When that feature declares a dB unit
it is dB; when it does not (the fake camera's `GainRaw`, 0–10 integer steps), it is the raw
device value and `controls.bounds("gain_db").unit` says "raw".

Time: `t_ns` is the device timestamp mapped onto CLOCK_MONOTONIC by the smallest seen
(arrival − device) offset, which lags true time by the minimum transport latency; by default the
device stamps exposure start, so half the exposure is added (mid-exposure).
"""

from __future__ import annotations

import ctypes
import ipaddress
import logging
import queue
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from appliance.config import MIN_HEARTBEAT_TIMEOUT_MS
from appliance.log import log_event
from drivers.base import (
    Camera,
    CameraError,
    CameraInfo,
    CameraLost,
    CameraUnavailable,
    ControlRange,
    Frame,
    FrameTimeout,
    monotonic_ns,
)
from drivers.gvcp import gvcp_alive

log = logging.getLogger("courtside.drivers.aravis")

TRIGGER_MODES = ("free", "software", "line0")
TIMESTAMP_AT = ("start", "mid", "end")
# Counters of arv_stream_get_info_uint64_by_name copied into stats().extra.
STREAM_INFOS = (
    "n_completed_buffers", "n_failures", "n_underruns", "n_timeouts", "n_aborted",
    "n_missing_frames", "n_size_mismatch_errors", "n_received_packets", "n_missing_packets",
    "n_error_packets", "n_resend_requests", "n_resent_packets", "n_transferred_bytes",
)
_EXTRA_REFRESH_NS = 500_000_000
GVBS_HEARTBEAT_TIMEOUT = 0x0938  # GigE Vision bootstrap register: heartbeat timeout in ms
_POP_SLICE_S = 0.05  # read() wakes this often to notice control-lost and queued control calls


def _aravis() -> Any:
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as exc:
        raise CameraUnavailable(
            "Aravis 0.8 is not available to Python",
            hint="apt-get install gir1.2-aravis-0.8 and pip install 'pygobject<3.51'",
        ) from exc
    return Aravis


def _is_ip(address: str) -> bool:
    try:
        ipaddress.ip_address(address)
        return True
    except ValueError:
        return False


@dataclass
class DeviceClock:
    """Maps device timestamps onto CLOCK_MONOTONIC.

    offset = min(arrival_mono − device_ns): the fastest frame bounds the latency. The estimate
    may rise by `drift_ppm` of the elapsed device time so two drifting clocks stay matched.
    """

    drift_ppm: float = 100.0
    offset_ns: int | None = None
    last_device_ns: int = 0

    def map(self, device_ns: int, arrival_mono_ns: int) -> int:
        candidate = arrival_mono_ns - device_ns
        if self.offset_ns is None or device_ns < self.last_device_ns:  # first frame, or clock reset
            self.offset_ns = candidate
        else:
            allowance = int((device_ns - self.last_device_ns) * self.drift_ppm * 1e-6)
            self.offset_ns = min(candidate, self.offset_ns + allowance)
        self.last_device_ns = device_ns
        return device_ns + self.offset_ns

    def reset(self) -> None:
        self.offset_ns = None
        self.last_device_ns = 0


class FrameIdUnwrapper:
    """GigE Vision 1.x block ids are 16 bit and skip 0 (…65534, 65535, 1, 2…): make them monotonic.

    A late id (a failed buffer handed over after a newer one) maps below the newest without
    moving it.
    """

    def __init__(self) -> None:
        self.last_raw: int | None = None
        self.seq = 0

    def peek(self, raw: int) -> int:
        """The sequence number of `raw` without recording it."""
        return self.seq + self._delta(raw)

    def __call__(self, raw: int) -> int:
        delta = self._delta(raw)
        if self.last_raw is None or delta > 0:
            self.seq += delta
            self.last_raw = raw
        return self.seq + min(delta, 0)

    def _delta(self, raw: int) -> int:
        if self.last_raw is None:
            return 0
        delta = raw - self.last_raw
        if raw <= 0xFFFF and self.last_raw <= 0xFFFF:
            # 16-bit ids cycle through 65535 values: take the shorter way round, either direction.
            delta = (delta + 0x7FFF) % 0xFFFF - 0x7FFF
        return delta


@dataclass
class _Slot:
    """One pooled buffer: the numpy memory Aravis writes into and the views we deliver."""

    memory: np.ndarray
    buffer: Any
    native: np.ndarray
    gray: np.ndarray
    delivered: Any = None  # weakref to the view the last Frame carries

    def in_use(self) -> bool:
        return self.delivered is not None and self.delivered() is not None


class AravisCamera(Camera):
    driver = "aravis"

    def __init__(
        self,
        address: str,
        name: str = "cam0",
        width: int = 0,
        height: int = 0,
        fps: float | None = 50.0,
        exposure_us: float | None = 2000.0,
        gain_db: float | None = None,
        pixel_format: str = "Mono8",
        packet_size: int = 1500,
        trigger_mode: str = "free",
        n_buffers: int = 16,
        socket_buffer_bytes: int = 0,
        packet_resend: bool = True,
        timestamp_at: str = "start",
        probe_interval_s: float = 0.25,
        heartbeat_timeout_ms: int = 0,
    ) -> None:
        """`address`: IP address (GigE Vision) or Aravis device id; width/height 0 keep the
        camera's; None leaves a control as the camera has it. `socket_buffer_bytes` 0 lets
        Aravis size the receive buffer. `probe_interval_s`: with no frame for that long, a GVCP
        read checks the camera is still there. `heartbeat_timeout_ms` (GigE Vision): how long the
        camera waits for our heartbeat before it drops us and stops streaming; 0 keeps the
        camera's own (usually 3000). Raise it where the host may stall for seconds."""
        super().__init__(name)
        if trigger_mode not in TRIGGER_MODES:
            raise CameraError(f"unknown trigger mode {trigger_mode!r}", hint=f"use one of {', '.join(TRIGGER_MODES)}")
        if timestamp_at not in TIMESTAMP_AT:
            raise CameraError(f"unknown timestamp_at {timestamp_at!r}", hint=f"use one of {', '.join(TIMESTAMP_AT)}")
        if heartbeat_timeout_ms < 0 or 0 < heartbeat_timeout_ms < MIN_HEARTBEAT_TIMEOUT_MS:
            raise CameraError(f"heartbeat_timeout_ms {heartbeat_timeout_ms} is not allowed",
                              hint=f"use 0 for the camera's own timeout, or at least {MIN_HEARTBEAT_TIMEOUT_MS} ms "
                                   "(Aravis sends a heartbeat every second)")
        if n_buffers < 3:
            raise CameraError("too few buffers", hint="n_buffers must be at least 3")
        self.address = address
        self.width, self.height = int(width), int(height)
        self.fps = fps
        self.exposure_us = exposure_us
        self.gain_db = gain_db
        self.pixel_format = "Mono8" if pixel_format in ("auto", "GREY") else pixel_format
        self.packet_size = int(packet_size)
        self.trigger_mode = trigger_mode
        self.n_buffers = int(n_buffers)
        self.socket_buffer_bytes = int(socket_buffer_bytes)
        self.packet_resend = packet_resend
        self.timestamp_at = timestamp_at
        self.probe_interval_s = probe_interval_s
        self.heartbeat_timeout_ms = int(heartbeat_timeout_ms)

        self._ar: Any = None
        self._cam: Any = None
        self._dev: Any = None
        self._stream: Any = None
        self._lost_handler: int | None = None
        self._is_gv = False
        self._lost = threading.Event()
        self._lost_reason = ""
        self._streaming = False
        self._want_streaming = False
        self._owner: int | None = None
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._slots: dict[int, _Slot] = {}
        self._held: list[_Slot] = []  # delivered, waiting for their Frame to be dropped
        self._convert: Callable[[_Slot], None] | None = None
        self._clock = DeviceClock()
        self._unwrap = FrameIdUnwrapper()
        self._exposure_cache = 0.0
        self._gain_cache = 0.0
        self._gain_unit = "raw"
        self._gain_step = 0.0
        self._status_counts: dict[str, int] = {}
        self._late_frames = 0
        self._extra_due_ns = 0
        self._last_activity_ns = 0
        self._info = CameraInfo(driver=self.driver, name=name, address=address)
        self._reaper: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        if self._cam is not None:
            return
        ar = self._ar = _aravis()
        if _is_ip(self.address) and not gvcp_alive(self.address, timeout_s=0.3, tries=2):
            # Aravis would spend seconds in retries; a GVCP read answers at once.
            raise CameraUnavailable(
                f"no GigE Vision camera answers at {self.address}",
                hint="check the camera's power, cable and IP address (arv-tool-0.8 lists cameras)",
            )
        try:
            cam = ar.Camera.new(self.address)
        except Exception as exc:  # GLib.Error
            raise CameraUnavailable(
                f"cannot open Aravis camera {self.address!r}: {exc}",
                hint="check the address or device id (arv-tool-0.8 lists them) and that no other program holds the camera",
            ) from exc
        self._cam, self._dev = cam, cam.get_device()
        self._lost.clear()
        self._lost_reason = ""
        self._lost_handler = self._dev.connect("control-lost", self._on_control_lost)
        self._owner = threading.get_ident()
        try:
            self._configure()
        except CameraError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise CameraUnavailable(f"cannot configure {self.address}: {exc}",
                                    hint="check the camera supports the requested size, format and rate") from exc
        self._reset_sequence()
        self._unwrap = FrameIdUnwrapper()
        self._clock.reset()
        log_event(log, "aravis_open", camera=self.name, address=self.address, model=self._info.model,
                  width=self._info.width, height=self._info.height, pixel_format=self._info.pixel_format,
                  packet_size=self._stats.extra.get("packet_size", 0), gain_unit=self._gain_unit)

    def _configure(self) -> None:
        cam, ar = self._cam, self._ar
        self._is_gv = bool(cam.is_gv_device())
        if self._is_gv:
            cam.gv_set_packet_size(self.packet_size)
            self._heartbeat_timeout(self.heartbeat_timeout_ms)
        available = list(cam.dup_available_pixel_formats_as_strings())
        if self.pixel_format not in available:
            raise CameraUnavailable(f"pixel format {self.pixel_format} not offered by {self.address}",
                                    hint=f"this camera offers {', '.join(available)}")
        cam.set_pixel_format_from_string(self.pixel_format)
        if self.width and self.height:
            wb, hb = cam.get_width_bounds(), cam.get_height_bounds()
            if not (wb.min <= self.width <= wb.max and hb.min <= self.height <= hb.max):
                raise CameraUnavailable(f"{self.width}x{self.height} is out of range for {self.address}",
                                        hint=f"width {wb.min}..{wb.max}, height {hb.min}..{hb.max}")
            cam.set_region(0, 0, self.width, self.height)
        # The frame rate first: on some cameras setting it switches the trigger off.
        if self.fps is not None and cam.is_frame_rate_available():
            cam.set_frame_rate(float(self.fps))
        if self.trigger_mode == "free":
            cam.clear_triggers()
        else:
            cam.set_trigger("Software" if self.trigger_mode == "software" else "Line0")
        gain_feature = "Gain" if self._dev.get_feature("Gain") is not None else "GainRaw"
        node = self._dev.get_feature(gain_feature)
        unit = node.get_unit() if node is not None and hasattr(node, "get_unit") else ""
        self._gain_unit = "dB" if unit and "db" in unit.lower() else "raw"
        self._gain_step = 1.0 if isinstance(node, ar.GcIntegerNode) else 0.0
        if self.exposure_us is not None:
            self.controls.set("exposure_us", float(self.exposure_us))
        if self.gain_db is not None:
            self.controls.set("gain_db", float(self.gain_db))
        self._exposure_cache = float(cam.get_exposure_time())
        self._gain_cache = float(cam.get_gain())
        region = cam.get_region()
        fmt = cam.get_pixel_format_as_string()
        self._info = CameraInfo(
            driver=self.driver, name=self.name, model=f"{cam.get_vendor_name()} {cam.get_model_name()}".strip(),
            serial=cam.get_device_serial_number() or "", address=self.address,
            width=int(region.width), height=int(region.height), pixel_format=fmt,
        )
        with self._stats_lock:
            self._stats.extra.update(
                packet_size=int(cam.gv_get_packet_size()) if self._is_gv else 0,
                gain_unit=self._gain_unit, trigger_mode=self.trigger_mode, device_id=cam.get_device_id() or "",
            )
        self._make_pool(int(cam.get_payload()), int(region.width), int(region.height), fmt)

    def _heartbeat_timeout(self, timeout_ms: int) -> None:
        """Set the camera's heartbeat timeout (0: leave it) and report the one in force.

        Through the GigE Vision bootstrap register every GigE camera has; the fake camera's
        GenICam file declares no feature for it. Only a timeout asked for makes a failure fatal."""
        try:
            if timeout_ms:
                self._dev.write_register(GVBS_HEARTBEAT_TIMEOUT, int(timeout_ms))
            actual = int(self._dev.read_register(GVBS_HEARTBEAT_TIMEOUT))
        except Exception as exc:  # GLib.Error
            if not timeout_ms:
                log_event(log, "aravis_heartbeat_unreadable", level=logging.DEBUG, camera=self.name, error=str(exc))
                return
            raise CameraUnavailable(f"cannot set the heartbeat timeout of {self.address}: {exc}",
                                    hint="set heartbeat_timeout_ms = 0 to keep the camera's own") from exc
        with self._stats_lock:
            self._stats.extra["heartbeat_timeout_ms"] = actual

    def _make_pool(self, payload: int, width: int, height: int, fmt: str) -> None:
        """Allocate the buffers once per open; Aravis writes straight into these numpy arrays."""
        ar = self._ar
        self._slots.clear()
        self._held.clear()
        self._convert = _converter(fmt)
        bpp = {"Mono16": 2, "RGB8": 3}.get(fmt, 1)
        for _ in range(self.n_buffers):
            memory = np.zeros(payload, np.uint8)
            buffer = ar.Buffer.new(payload, memory.ctypes.data)
            image = memory[: width * height * bpp]
            if fmt == "RGB8":
                native = image.reshape(height, width, 3)
            elif fmt == "Mono16":
                native = image.view(np.uint16).reshape(height, width)
            else:
                native = image.reshape(height, width)
            gray = native if self._convert is None else np.zeros((height, width), np.uint8)
            self._slots[id(buffer)] = _Slot(memory, buffer, native, gray)

    def close(self) -> None:
        if self._cam is None:
            return
        try:
            if self._streaming and not self._lost.is_set():
                self.stop()
        finally:
            self._streaming = False
            if self._dev is not None and self._lost_handler is not None:
                self._dev.disconnect(self._lost_handler)
            self._lost_handler = None
            dead = [self._stream, self._dev, self._cam]
            self._stream = self._dev = self._cam = None
            self._held.clear()
            if self._lost.is_set():
                self._dispose_later(dead, keep=list(self._slots.values()))
            dead.clear()  # a live camera is disposed here: stream thread joined, control released
            log_event(log, "aravis_close", camera=self.name, address=self.address)

    def _dispose_later(self, dead: list[Any], keep: list[_Slot]) -> None:
        """Drop a lost camera's objects on a reaper thread.

        Their dispose writes registers to a device that is gone (stream ~2.5 s, device ~5 s of
        GVCP retries), and PyGObject holds the GIL while it unrefs, which would freeze every
        thread. So we take our own GObject reference, let the Python wrappers go (not the last
        reference: instant), and drop ours with g_object_unref through ctypes, which releases
        the GIL. Nobody else holds these objects and each uses only its own sockets, so this is
        the one piece of Aravis work done off the owning thread; reconnect() waits for it
        before opening the camera again, so a stale write cannot hit the new session.
        """
        pointers = [_gobject_ref(obj) for obj in dead if obj is not None]
        dead.clear()

        def reap() -> None:
            for pointer in pointers:  # stream first: it holds the device
                _gobject().g_object_unref(pointer)
            keep.clear()  # the pool's memory outlives the stream thread that wrote into it

        self._reaper = threading.Thread(target=reap, name=f"aravis-reap-{self.name}", daemon=True)
        self._reaper.start()

    def start(self) -> None:
        self._require_open()
        if self._streaming:
            return
        self._owner = threading.get_ident()
        try:
            stream = self._cam.create_stream(None, None)
        except Exception as exc:
            raise CameraUnavailable(f"cannot create the stream of {self.address}: {exc}",
                                    hint="another program may be streaming from this camera") from exc
        if self._is_gv:
            ar = self._ar
            stream.set_property("packet-resend", ar.GvStreamPacketResend.ALWAYS if self.packet_resend
                                else ar.GvStreamPacketResend.NEVER)
            if self.socket_buffer_bytes > 0:
                stream.set_property("socket-buffer", ar.GvStreamSocketBuffer.FIXED)
                stream.set_property("socket-buffer-size", self.socket_buffer_bytes)
        self._held = [slot for slot in self._slots.values() if slot.in_use()]
        for slot in self._slots.values():
            if not slot.in_use():
                stream.push_buffer(slot.buffer)
        self._stream = stream
        self._call_camera(self._cam.start_acquisition)
        self._streaming = self._want_streaming = True
        self._last_activity_ns = monotonic_ns()
        log_event(log, "aravis_start", camera=self.name, n_buffers=self.n_buffers)

    def stop(self) -> None:
        self._want_streaming = False
        if not self._streaming:
            return
        self._streaming = False
        try:
            if not self._lost.is_set():
                self._refresh_extra()
                self._call_camera(self._cam.stop_acquisition)
        finally:
            self._stream = None
            self._held.clear()
            log_event(log, "aravis_stop", camera=self.name)

    def reconnect(self, timeout_s: float = 0.0, poll_s: float = 0.1) -> None:
        """Close and reopen by address (and restart streaming if it was streaming).

        Retries for `timeout_s`; raises CameraUnavailable if the camera is not back by then.
        """
        resume = self._want_streaming
        deadline = time.monotonic() + timeout_s
        self.close()
        while True:
            try:
                if _is_ip(self.address) and not gvcp_alive(self.address, timeout_s=0.2, tries=1):
                    raise CameraUnavailable(f"no GigE Vision camera answers at {self.address}",
                                            hint="check the camera's power, cable and IP address")
                reaper = self._reaper
                if reaper is not None:
                    # The old objects' dispose finishes quickly now that the camera answers.
                    reaper.join(max(0.0, deadline - time.monotonic()))
                    if reaper.is_alive():
                        raise CameraUnavailable(f"{self.name}: the lost session is still being torn down",
                                                hint="try reconnect() again in a few seconds")
                    self._reaper = None
                self.open()
                break
            except CameraUnavailable:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(poll_s)
        log_event(log, "aravis_reconnected", camera=self.name, address=self.address)
        if resume:
            self.start()

    @property
    def lost(self) -> bool:
        return self._lost.is_set()

    # ------------------------------------------------------------------ frames
    def read(self, timeout_s: float = 1.0) -> Frame:
        if self._lost.is_set():
            self._release_lost()
            raise self._lost_error()
        if not self._streaming or self._stream is None:
            raise CameraError(f"{self.name} is not streaming", hint="call start() before read()")
        ar = self._ar
        success = ar.BufferStatus.SUCCESS
        stream = self._stream
        self._recycle(stream)
        deadline = monotonic_ns() + int(timeout_s * 1e9)
        while True:
            self._run_queued_calls()
            now = monotonic_ns()
            remaining_s = (deadline - now) / 1e9
            if remaining_s <= 0:
                if len(self._held) == len(self._slots):
                    raise FrameTimeout(f"no frame from {self.name}: all {len(self._slots)} buffers are held by Frames",
                                       hint="drop or copy Frames sooner, or raise n_buffers")
                raise FrameTimeout(f"no frame from {self.name} within {timeout_s:g} s",
                                   hint="check the trigger source and the frame rate")
            buffer = stream.timeout_pop_buffer(int(min(remaining_s, _POP_SLICE_S) * 1e6))
            if self._lost.is_set():
                if buffer is not None:
                    stream.push_buffer(buffer)
                self._release_lost()
                raise self._lost_error()
            now = monotonic_ns()
            if buffer is None:
                self._probe_if_idle(now)
                continue
            self._last_activity_ns = now
            status = buffer.get_status()
            if status != success:
                self._count_bad_buffer(buffer, status)
                stream.push_buffer(buffer)
                continue
            if self._is_late(buffer):
                stream.push_buffer(buffer)
                continue
            frame = self._frame_from(buffer, now)
            if now >= self._extra_due_ns:
                self._refresh_extra()
                self._extra_due_ns = now + _EXTRA_REFRESH_NS
            return frame

    def _frame_from(self, buffer: Any, now_ns: int) -> Frame:
        slot = self._slots[id(buffer)]
        seq = self._unwrap(buffer.get_frame_id())
        device_ns = buffer.get_timestamp()
        # system timestamp is CLOCK_REALTIME at arrival; move it onto CLOCK_MONOTONIC.
        arrival_mono = buffer.get_system_timestamp() - (time.time_ns() - monotonic_ns())
        if arrival_mono <= 0 or arrival_mono > now_ns:
            arrival_mono = now_ns
        exposure_us = self._exposure_cache
        if device_ns:
            t_ns = self._clock.map(device_ns, arrival_mono)
            if self.timestamp_at == "start":
                t_ns += int(exposure_us * 500)
            elif self.timestamp_at == "end":
                t_ns -= int(exposure_us * 500)
        else:
            t_ns = arrival_mono  # device gives no timestamp: arrival is all we know
        if self._convert is not None:
            self._convert(slot)
            data, fmt = slot.gray[...], "Mono8"
            meta = {"native_format": self._info.pixel_format}
        else:
            data, fmt, meta = slot.native[...], self._info.pixel_format, {}
        # A fresh view (no pixel copy) per frame: its lifetime tells when the buffer is free again.
        slot.delivered = weakref.ref(data)
        self._held.append(slot)
        self._account(seq, t_ns)
        return Frame(data=data, seq=seq, t_ns=t_ns, exposure_us=exposure_us, gain_db=self._gain_cache,
                     pixel_format=fmt, width=self._info.width, height=self._info.height, meta=meta)

    def _recycle(self, stream: Any) -> None:
        """Give the camera back every delivered buffer whose Frame nobody holds any more."""
        held = self._held
        i = 0
        while i < len(held):
            slot = held[i]
            if slot.in_use():
                i += 1
            else:
                slot.delivered = None
                stream.push_buffer(slot.buffer)
                del held[i]

    def _is_late(self, buffer: Any) -> bool:
        """A whole frame older than one already delivered: its id was counted as a gap, and
        delivering it would send time backwards to the recorder."""
        seq = self._unwrap.peek(buffer.get_frame_id())
        with self._stats_lock:
            last = self._stats.last_seq
            if last is None or seq > last:
                return False
            self._late_frames += 1
            self._stats.extra["late_frames"] = self._late_frames
        return True

    def _count_bad_buffer(self, buffer: Any, status: Any) -> None:
        """Count a failed buffer by status; a new frame id in it is one dropped frame."""
        nick = getattr(status, "value_nick", str(status))
        self._status_counts[nick] = self._status_counts.get(nick, 0) + 1
        raw_id = buffer.get_frame_id()
        with self._stats_lock:
            s = self._stats
            # Id 0 (no leader seen) and ids already passed (leftover packets of a finished frame
            # make a second buffer) are not new frames: the id gap counts those frames once.
            seq = self._unwrap(raw_id) if raw_id else None
            if seq is not None and (s.last_seq is None or seq > s.last_seq):
                if s.last_seq is not None:
                    s.frames_dropped += seq - s.last_seq - 1
                s.last_seq = seq
                s.frames_dropped += 1
            s.extra["buffer_status"] = dict(self._status_counts)

    def _probe_if_idle(self, now_ns: int) -> None:
        """No frame for a while: ask the camera directly (the heartbeat thread takes ~5 s)."""
        if not self._is_gv or not _is_ip(self.address):
            return
        if now_ns - self._last_activity_ns < self.probe_interval_s * 1e9:
            return
        if gvcp_alive(self.address, timeout_s=0.2, tries=2):
            self._last_activity_ns = monotonic_ns()
            return
        self._mark_lost("camera stopped answering GVCP register reads")

    def _refresh_extra(self) -> None:
        stream = self._stream
        if stream is None:
            return
        values = {n: int(stream.get_info_uint64_by_name(n)) for n in STREAM_INFOS}
        with self._stats_lock:
            self._stats.extra.update(values)
            self._stats.extra["buffer_status"] = dict(self._status_counts)
            self._stats.extra["clock_offset_ns"] = self._clock.offset_ns
            self._stats.extra["buffers_held"] = len(self._held)

    # ------------------------------------------------------------------ loss
    def _on_control_lost(self, *_args: Any) -> None:
        # Runs on Aravis's heartbeat thread: touch nothing but the event.
        self._mark_lost("control-lost from Aravis")

    def _mark_lost(self, reason: str) -> None:
        if not self._lost.is_set():
            self._lost_reason = reason
            self._lost.set()
            self._account_error()
            log_event(log, "aravis_camera_lost", level=logging.WARNING, camera=self.name,
                      address=self.address, reason=reason)

    def _release_lost(self) -> None:
        """Hand a lost camera's Aravis objects to the reaper now, on the owning thread, so that
        a caller who drops this object instead of closing it does not freeze in their dispose."""
        if self._cam is not None:
            self.close()

    def _lost_error(self) -> CameraLost:
        return CameraLost(f"camera {self.name} at {self.address} was lost ({self._lost_reason})",
                          hint="check its power and cable; reconnect() picks it up again when it is back")

    # ------------------------------------------------------------------ controls
    def trigger(self) -> None:
        """Fire one software trigger (trigger_mode="software")."""
        self._require_open()
        self._on_owner(lambda: self._call_camera(self._cam.software_trigger))

    def _control_bounds(self, name: str) -> ControlRange:
        self._require_open()
        return self._on_owner(lambda: self._bounds_now(name))

    def _bounds_now(self, name: str) -> ControlRange:
        cam = self._cam
        if name == "exposure_us":
            lo, hi = self._call_camera(cam.get_exposure_time_bounds)
            return ControlRange(lo, hi, 0.0, "µs")
        if name == "gain_db":
            lo, hi = self._call_camera(cam.get_gain_bounds)
            return ControlRange(lo, hi, self._gain_step, self._gain_unit)
        lo, hi = self._call_camera(cam.get_frame_rate_bounds)
        return ControlRange(lo, hi, 0.0, "Hz")

    def _control_get(self, name: str) -> float:
        self._require_open()
        cam = self._cam
        getter = {"exposure_us": cam.get_exposure_time, "gain_db": cam.get_gain,
                  "frame_rate_hz": cam.get_frame_rate}[name]
        value = float(self._on_owner(lambda: self._call_camera(getter)))
        if name == "exposure_us":
            self._exposure_cache = value
        elif name == "gain_db":
            self._gain_cache = value
        return value

    def _control_set(self, name: str, value: float) -> None:
        self._require_open()
        cam = self._cam
        setter = {"exposure_us": cam.set_exposure_time, "gain_db": cam.set_gain,
                  "frame_rate_hz": cam.set_frame_rate}[name]
        self._on_owner(lambda: self._call_camera(setter, value))
        log_event(log, "aravis_control_set", camera=self.name, control=name, value=value)

    def _on_owner(self, fn: Callable[[], Any], timeout_s: float = 3.0) -> Any:
        """Run `fn` on the owning thread: directly if we are it (or nobody is reading)."""
        if threading.get_ident() == self._owner or not self._streaming:
            return fn()
        done = threading.Event()
        box: dict[str, Any] = {}
        self._calls.put((fn, done, box))
        if not done.wait(timeout_s):
            raise CameraError(f"{self.name}: the capture thread did not run the control call",
                              hint="a control change while streaming needs a thread calling read()")
        if "error" in box:
            raise box["error"]
        return box.get("result")

    def _run_queued_calls(self) -> None:
        while not self._calls.empty():
            try:
                fn, done, box = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                box["result"] = fn()
            except BaseException as exc:  # handed to the waiting thread
                box["error"] = exc
            done.set()

    def _call_camera(self, fn: Callable[..., Any], *args: Any) -> Any:
        if self._lost.is_set():
            raise self._lost_error()
        try:
            return fn(*args)
        except Exception as exc:  # GLib.Error from the device
            if self._is_gv and _is_ip(self.address) and not gvcp_alive(self.address, timeout_s=0.2):
                self._mark_lost(f"control call failed: {exc}")
                raise self._lost_error() from exc
            raise CameraError(f"{self.name}: camera refused the request: {exc}",
                              hint="check the value against controls.bounds()") from exc

    def _require_open(self) -> None:
        if self._cam is None:
            if self._lost.is_set():
                raise self._lost_error()
            raise CameraError(f"{self.name} is not open", hint="call open() first")

    def info(self) -> CameraInfo:
        return self._info


def _load_gobject() -> Any:
    lib = ctypes.CDLL("libgobject-2.0.so.0")  # CDLL (not PyDLL): calls release the GIL
    lib.g_object_ref.argtypes = [ctypes.c_void_p]
    lib.g_object_ref.restype = ctypes.c_void_p
    lib.g_object_unref.argtypes = [ctypes.c_void_p]
    lib.g_object_unref.restype = None
    ctypes.pythonapi.PyCapsule_GetPointer.restype = ctypes.c_void_p
    ctypes.pythonapi.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    return lib


_GOBJECT_LIB: Any = None


def _gobject() -> Any:
    global _GOBJECT_LIB
    if _GOBJECT_LIB is None:
        _GOBJECT_LIB = _load_gobject()
    return _GOBJECT_LIB


def _gobject_ref(obj: Any) -> int:
    """A new C reference to a PyGObject's GObject (the wrapper keeps its own)."""
    lib = _gobject()  # sets the ctypes signatures first
    pointer = ctypes.pythonapi.PyCapsule_GetPointer(obj.__gpointer__, None)
    return int(lib.g_object_ref(pointer))


def _converter(fmt: str) -> Callable[[_Slot], None] | None:
    """How a pooled buffer becomes gray, in place into the slot's own gray array."""
    if fmt == "Mono8":
        return None
    import cv2

    bayer = {
        "BayerRG8": cv2.COLOR_BayerRGGB2GRAY, "BayerBG8": cv2.COLOR_BayerBGGR2GRAY,
        "BayerGR8": cv2.COLOR_BayerGRBG2GRAY, "BayerGB8": cv2.COLOR_BayerGBRG2GRAY,
    }
    if fmt in bayer:
        code = bayer[fmt]
        return lambda s: cv2.cvtColor(s.native, code, dst=s.gray)
    if fmt == "RGB8":
        return lambda s: cv2.cvtColor(s.native, cv2.COLOR_RGB2GRAY, dst=s.gray)
    if fmt == "Mono16":
        return lambda s: np.right_shift(s.native, 8, out=s.gray, casting="unsafe")
    raise CameraUnavailable(f"pixel format {fmt} is not supported by courtside",
                            hint="use Mono8, Bayer*8, RGB8 or Mono16")
