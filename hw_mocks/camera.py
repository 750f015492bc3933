"""MockCamera: a drivers.base.Camera that shows a CourtWorld.

Realtime mode behaves like a free-running sensor: frame k's mid-exposure is at
t_anchor + k·period on CLOCK_MONOTONIC, it becomes readable after its exposure ends, and a reader
slower than the frame rate loses the oldest frames once `buffers` are queued (a sequence gap, as
V4L2 reports it). World time of a frame = t_ns − world_t0_ns. With realtime=False frames come as
fast as they are read, on simulated timestamps (world_t0_ns = 0 unless given).
"""

from __future__ import annotations

import logging
import threading
import weakref
from typing import Callable

import numpy as np

from appliance.log import log_event
from drivers.base import (
    Camera,
    CameraInfo,
    CameraLost,
    CameraUnavailable,
    ControlRange,
    Frame,
    FrameTimeout,
    monotonic_ns,
)
from hw_mocks.render_process import RenderProcess
from hw_mocks.scene import CourtWorld

log = logging.getLogger("courtside.hw_mocks.camera")

EXPOSURE_MIN_US = 10.0
GAIN_RANGE_DB = (0.0, 24.0)
GAIN_STEP_DB = 0.1
FPS_RANGE_HZ = (1.0, 120.0)
READOUT_NS = 1_000_000  # from end of exposure until the frame is readable


class MockCamera(Camera):
    """One camera on one world (a CourtWorld is not thread-safe: give each camera its own)."""

    driver = "mock"

    def __init__(
        self,
        world: CourtWorld,
        name: str = "mock0",
        fps: float | None = None,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        realtime: bool = True,
        world_t0_ns: int | None = None,
        world_start_s: float = 0.0,
        buffers: int = 4,
        control_latency_frames: int = 0,
        seed: int | None = None,
        world_factory: Callable[[], CourtWorld] | None = None,
    ) -> None:
        """world_factory: a picklable callable that makes the same world as `world`; given, the
        frames render on a process of their own (hw_mocks.render_process), as a sensor's would, and
        the reading thread does not hold the GIL meanwhile. `world` stays for info and truth."""
        super().__init__(name)
        self.world = world
        cfg = world.config
        self.realtime = realtime
        self._fps = float(fps or cfg.fps)
        self._exposure_us = float(exposure_us if exposure_us is not None else cfg.exposure_us)
        self._gain_db = float(gain_db if gain_db is not None else cfg.gain_db)
        self._applied = {"exposure_us": self._exposure_us, "gain_db": self._gain_db}
        self._pending: list[tuple[int, str, float]] = []  # (frame index it applies from, name, value)
        self._latency = int(control_latency_frames)
        self._buffers = max(1, int(buffers))
        self._seed = cfg.seed if seed is None else int(seed)
        self._world_start_ns = int(round(world_start_s * 1e9))
        self.world_t0_ns: int | None = world_t0_ns if world_t0_ns is not None else (None if realtime else 0)
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._open = False
        self._streaming = False
        self._plugged = True
        self._lost = False
        self._next_k = 0
        self._anchor_k = 0
        self._anchor_t_ns = 0
        self._drop_pending = 0
        # How much later than a real sensor the mock delivered its last frame: its rendering runs
        # on the host's CPU, a real sensor's never does. The ring that overflows when the reader
        # falls `buffers` frames behind runs on the clock without it (the sensor's clock: now
        # minus this), so frames are lost to the reader's own delays, never to the mock's.
        self._render_late_ns = 0
        self._stall_until_ns: int | None = None  # realtime: no frames before this time
        self._stall_s_pending = 0.0  # simulated mode: seconds without frames, still to pass
        self._sensor: RenderProcess | None = None
        if world_factory is not None:
            cam = world.camera
            sensor = RenderProcess(world_factory, cam.width, cam.height, name=name,
                                   warm=(self._exposure_us, self._gain_db))
            try:
                sensor.start()  # builds its world while the daemon makes its other parts
            except OSError as exc:  # no /dev/shm, no process to spare (a sandbox): render here, as before
                log_event(log, "mock_sensor_process_unavailable", logging.WARNING, camera=name, error=str(exc),
                          hint="frames render in the reading thread; two such cameras may not keep up")
            else:
                self._sensor = sensor
                weakref.finalize(self, sensor.close)

    @property
    def sensor_pid(self) -> int | None:
        """The pid of the process that renders the frames (None: they render in the reader's thread)."""
        return None if self._sensor is None else self._sensor.pid

    def shutdown(self) -> None:
        """Stop the sensor process, if any (the camera cannot stream after this)."""
        if self._sensor is not None:
            self._sensor.close()

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        with self._lock:
            if not self._plugged:
                raise CameraUnavailable(f"mock camera {self.name} is unplugged", hint="replug it (replug()) and open again")
            if self._open:
                return
            self._open, self._lost = True, False
            self._next_k = self._anchor_k = 0
            self._pending.clear()
            self._reset_sequence()
        if self._sensor is not None:
            try:
                self._sensor.wait_ready()  # the sensor clock must not run before it can render
            except CameraLost as exc:
                with self._lock:
                    self._open = False
                raise CameraUnavailable(exc.message, hint=exc.hint) from None
        log_event(log, "camera_open", camera=self.name, driver=self.driver)

    def close(self) -> None:
        with self._lock:
            self._open = self._streaming = False
            self._wake.set()

    def start(self) -> None:
        with self._lock:
            if not self._open:
                raise CameraUnavailable(f"mock camera {self.name} is not open", hint="call open() first")
            if self._lost:
                raise CameraLost(f"mock camera {self.name} was unplugged", hint="close it and open it again")
            if self._streaming:
                return
            period = self._period_ns()
            self._anchor_k = self._next_k
            if self.realtime:
                self._anchor_t_ns = monotonic_ns() + period
                if self.world_t0_ns is None:
                    self.world_t0_ns = self._anchor_t_ns - self._world_start_ns
            else:
                assert self.world_t0_ns is not None
                self._anchor_t_ns = self.world_t0_ns + self._world_start_ns + self._next_k * period
            self._streaming = True
            self._render_late_ns = 0
            self._wake.clear()

    def stop(self) -> None:
        with self._lock:
            self._streaming = False
            self._wake.set()

    def info(self) -> CameraInfo:
        cam, cfg = self.world.camera, self.world.config
        return CameraInfo(driver=self.driver, name=self.name, model=f"CourtWorld {cfg.preset}",
                          serial=f"seed-{cfg.seed}", address=f"mock://{cfg.preset}/{cfg.seed}",
                          width=cam.width, height=cam.height, pixel_format="GREY")

    # ------------------------------------------------------------------ fault injection
    def inject_drop(self, n: int = 1) -> None:
        """The next n frames are lost (their sequence numbers are skipped)."""
        with self._lock:
            self._drop_pending += int(n)

    def unplug(self) -> None:
        """Pull the cable: reads raise CameraLost, open raises CameraUnavailable until replug()."""
        with self._lock:
            self._plugged = False
            if self._open:
                self._lost = True
            self._wake.set()
        log_event(log, "camera_unplugged", level=logging.WARNING, camera=self.name)

    def replug(self) -> None:
        with self._lock:
            self._plugged = True

    def inject_stall(self, seconds: float) -> None:
        """No frames for `seconds` from now (a hung USB transfer); the sequence keeps counting."""
        with self._lock:
            if self.realtime:
                self._stall_until_ns = monotonic_ns() + int(seconds * 1e9)
            else:
                self._stall_s_pending += float(seconds)

    # ------------------------------------------------------------------ controls
    def _period_ns(self) -> int:
        return int(round(1e9 / self._fps))

    def _control_bounds(self, name: str) -> ControlRange:
        if name == "exposure_us":
            return ControlRange(EXPOSURE_MIN_US, 1e6 / self._fps, 1.0, "µs")
        if name == "gain_db":
            return ControlRange(GAIN_RANGE_DB[0], GAIN_RANGE_DB[1], GAIN_STEP_DB, "dB")
        return ControlRange(FPS_RANGE_HZ[0], FPS_RANGE_HZ[1], 0.0, "Hz")

    def _control_get(self, name: str) -> float:
        with self._lock:
            if name == "frame_rate_hz":
                return self._fps
            return self._exposure_us if name == "exposure_us" else self._gain_db

    def _control_set(self, name: str, value: float) -> None:
        with self._lock:
            if name == "frame_rate_hz":
                self._set_fps(value)
                return
            if name == "exposure_us":
                value = float(round(value))  # the sensor counts whole microseconds
                self._exposure_us = value
            else:
                value = round(value / GAIN_STEP_DB) * GAIN_STEP_DB
                self._gain_db = value
            self._pending.append((self._next_k + self._latency, name, value))

    def _set_fps(self, fps: float) -> None:
        # Re-anchor so the next frame keeps its time and later ones follow the new period.
        t_next = self._frame_t_ns(self._next_k)
        self._fps = float(fps)
        self._anchor_k, self._anchor_t_ns = self._next_k, t_next
        max_exp = 1e6 / self._fps
        if self._exposure_us > max_exp:  # the shutter cannot stay open longer than a frame
            self._exposure_us = float(np.floor(max_exp))
            self._pending.append((self._next_k, "exposure_us", self._exposure_us))

    # ------------------------------------------------------------------ frames
    def _frame_t_ns(self, k: int) -> int:
        return self._anchor_t_ns + (k - self._anchor_k) * self._period_ns()

    def _ready_ns(self, k: int) -> int:
        return self._frame_t_ns(k) + int(self._applied["exposure_us"] * 500) + READOUT_NS

    def _check_readable(self) -> None:
        if self._lost or (self._open and not self._plugged):
            raise CameraLost(f"mock camera {self.name} was unplugged", hint="replug it, then close and open it again")
        if not self._open or not self._streaming:
            raise CameraUnavailable(f"mock camera {self.name} is not streaming", hint="call open() and start() first")

    def _pick_frame_realtime(self, timeout_s: float) -> int:
        deadline = monotonic_ns() + int(timeout_s * 1e9)
        while True:
            with self._lock:
                self._check_readable()
                k = self._next_k + self._drop_pending
                self._drop_pending = 0
                if self._stall_until_ns is not None:
                    while self._frame_t_ns(k) < self._stall_until_ns:
                        k += 1
                now = monotonic_ns()
                period = self._period_ns()
                # a slow reader: the ring holds `buffers` frames, older ones were overwritten
                delay = self._ready_ns(self._anchor_k) - self._anchor_t_ns  # exposure end + readout
                sensor_now = now - self._render_late_ns
                newest = self._anchor_k + (sensor_now - delay - self._anchor_t_ns) // period  # last readable frame
                if newest - k >= self._buffers:
                    k = int(newest - self._buffers + 1)
                self._next_k = k
                ready = self._ready_ns(k)
            if ready <= now:
                return k
            if ready > deadline:
                self._wake.wait(max(0.0, (deadline - now) / 1e9))
                with self._lock:
                    self._check_readable()
                raise FrameTimeout(f"no frame from {self.name} within {timeout_s:g} s",
                                   hint="the camera may be stalled; it is still there")
            self._wake.wait((ready - now) / 1e9)

    def _pick_frame_simulated(self, timeout_s: float) -> int:
        with self._lock:
            self._check_readable()
            k = self._next_k + self._drop_pending
            self._drop_pending = 0
            if self._stall_s_pending > 0:
                skip = int(np.ceil(self._stall_s_pending * self._fps))
                stalled = self._stall_s_pending
                self._stall_s_pending = 0.0
                self._next_k = k + skip
                if stalled >= timeout_s:
                    raise FrameTimeout(f"no frame from {self.name} within {timeout_s:g} s",
                                       hint="the camera may be stalled; it is still there")
                k += skip
            self._next_k = k
            return k

    def read(self, timeout_s: float = 1.0) -> Frame:
        called_ns = monotonic_ns()
        owed_ns = self._render_late_ns
        k = self._pick_frame_realtime(timeout_s) if self.realtime else self._pick_frame_simulated(timeout_s)
        with self._lock:
            for item in [p for p in self._pending if p[0] <= k]:
                self._applied[item[1]] = item[2]
                self._pending.remove(item)
            exposure_us, gain_db = self._applied["exposure_us"], self._applied["gain_db"]
            t_ns = self._frame_t_ns(k)
            self._next_k = k + 1
            t0 = self.world_t0_ns or 0
            if self._sensor is not None:  # the frame after this one, as it will be exposed
                nxt = dict(self._applied)
                nxt.update({n: v for i, n, v in self._pending if i <= k + 1})
                ahead = (self._frame_t_ns(k + 1) - t0, nxt["exposure_us"], nxt["gain_db"], self._frame_seed(k + 1))
        seed = self._frame_seed(k)
        if self._sensor is not None:
            img = self._sensor.render(t_ns - t0, exposure_us, gain_db, seed)
            self._sensor.prefetch(*ahead)
        else:
            img = self.world.render(t_ns - t0, exposure_us, gain_db, np.random.default_rng(seed))
        frame = Frame(data=img, seq=k, t_ns=t_ns, exposure_us=exposure_us, gain_db=gain_db, pixel_format="GREY",
                      meta={"world_t_ns": t_ns - t0})
        if self.realtime:  # a real sensor had it there at its ready time, or when asked if later
            due_ns = max(called_ns - owed_ns, self._ready_ns(k))  # on the sensor's clock
            with self._lock:
                self._render_late_ns = max(0, monotonic_ns() - due_ns)
                owed_ms = self._render_late_ns / 1e6
            with self._stats_lock:
                extra = self._stats.extra
                extra["render_late_ms"] = round(owed_ms, 1)
                extra["render_late_max_ms"] = round(max(owed_ms, extra.get("render_late_max_ms", 0.0)), 1)
        self._account(k, t_ns)
        return frame

    def _frame_seed(self, k: int) -> list[int]:
        """Frame k's noise stream (the same whichever process renders it)."""
        return [self._seed, k & 0xFFFFFFFF, 0xCA]

    def world_time_ns(self, t_ns: int) -> int:
        """World time of a sensor timestamp (for mapping truth onto frames)."""
        return int(t_ns) - int(self.world_t0_ns or 0)
