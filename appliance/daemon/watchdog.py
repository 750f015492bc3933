"""One camera's supervision: open it, run the recorder's capture thread on it
(appliance.recording.service.CameraRecording, the same loop `courtside record` uses), and when the
camera stops delivering (no frame for N s, or it is lost) close it, reset its USB port if it is a
USB camera, and reopen it with exponential back-off. Recording goes on in a new segment.

Capture never waits on anything downstream: Recorder.submit only enqueues (the recorder has its
own bounded queue and reports its depth). This thread only watches; it never reads frames.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from appliance.config import CameraConfig
from appliance.log import log_event
from appliance.recording.recorder import Recorder
from appliance.recording.service import CameraRecording
from drivers.base import Camera, CameraError, CameraUnavailable, ControlOutOfRange

log = logging.getLogger("courtside.daemon.capture")

Opener = Callable[[CameraConfig], Camera]


@dataclass
class CaptureStatus:
    name: str
    state: str  # starting | streaming | reconnecting | stopped
    fps: float = 0.0
    frames_delivered: int = 0
    frames_dropped: int = 0
    errors: int = 0
    reopens: int = 0
    last_frame_age_s: float | None = None
    exposure_us: float | None = None
    gain_db: float | None = None
    frame_rate_hz: float | None = None
    last_error: str = ""
    extra: dict[str, Any] = field(default_factory=dict)  # the driver's own figures (CameraStats.extra)


def default_opener(cam_cfg: CameraConfig, frames_held: int = 0) -> Camera:
    """A camera for `cam_cfg`, not yet opened (CaptureService opens it and applies the controls).
    frames_held: the recorder queue's depth (an Aravis camera's pool must outgrow it)."""
    if cam_cfg.driver == "mock":  # simulation, on request: one MockCamera kept across reopens
        from appliance.daemon.sim import default_sim

        return default_sim().opener(cam_cfg)
    from drivers.factory import make_camera  # the product's drivers; imported only when running

    return make_camera(cam_cfg, frames_held=frames_held)


def default_usb_reset(cam_cfg: CameraConfig) -> bool:
    """Port-reset a hung USB camera; False when it is not a USB device or the reset failed."""
    try:
        from drivers import usb
    except ImportError:
        return False
    reset = getattr(usb, "reset_device", None)
    if reset is None:
        return False
    try:
        return bool(reset(cam_cfg.address))
    except Exception as exc:  # a failed reset is logged and the reopen is tried anyway
        log_event(log, "usb_reset_failed", logging.WARNING, camera=cam_cfg.name, error=str(exc))
        return False


class CaptureService:
    """Owns one Camera and its CameraRecording; thread-safe status and controls."""

    POLL_S = 0.05  # how quickly a lost camera is noticed

    def __init__(self, cfg: CameraConfig, recorder: Recorder, *, no_frames_s: float = 5.0,
                 backoff_max_s: float = 30.0, opener: Opener = default_opener,
                 usb_reset: Callable[[CameraConfig], bool] = default_usb_reset) -> None:
        self.cfg = cfg
        self.recorder = recorder
        self.no_frames_s = no_frames_s
        self.backoff_max_s = backoff_max_s
        self._opener = opener
        self._usb_reset = usb_reset
        self._cam: Camera | None = None
        self._prepared: Camera | None = None
        self._rec: CameraRecording | None = None
        self._lock = threading.RLock()  # guards _cam and its controls (drivers are not all thread-safe)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._state = "starting"
        self._opened_mono = 0.0
        self._reopens = 0
        self._last_error = ""
        self._controls: dict[str, float] = {
            "exposure_us": cfg.exposure_us, "gain_db": cfg.gain_db, "frame_rate_hz": cfg.fps,
        }
        self._applied: dict[str, float] = {}
        self._prev_stats: tuple[int, int, int] = (0, 0, 0)  # totals of cameras closed before
        self.healthy_once = False  # streamed > 2 s since the last open: back-off starts over
        self.ever_streamed = threading.Event()

    # ------------------------------------------------------------------ lifecycle
    def prepare(self) -> None:
        """Make the camera object now, before any camera of this process streams: making one can be
        slow (a mock camera builds its world for ~1 s, holding the GIL) and would starve the
        capture threads already running. A failure here is left for the reopen loop."""
        try:
            self._prepared = self._opener(self.cfg)
        except CameraError as exc:
            self._last_error = str(exc)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"watch-{self.cfg.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop capturing and close the camera; the recorder stays (its owner closes it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._pause()
        self._close_camera()
        self._state = "stopped"

    @property
    def alive(self) -> bool:
        """The watch thread runs, and so does the capture thread while the camera is open."""
        if self._thread is None or not self._thread.is_alive():
            return False
        rec = self._rec
        return self._state != "streaming" or rec is None or rec.alive or self._cam is None

    @property
    def healthy(self) -> bool:
        age = self._age()
        return self._state == "streaming" and age is not None and age < self.no_frames_s

    def _age(self) -> float | None:
        rec = self._rec
        last = rec.seconds_since_last_frame() if rec is not None else None
        if self._state != "streaming":
            return last
        since_open = time.monotonic() - self._opened_mono
        return since_open if last is None else min(last, since_open)

    # ------------------------------------------------------------------ the loop
    def _run(self) -> None:
        backoff = 0.5
        first = True
        while not self._stop.is_set():
            try:
                self._open()
            except CameraError as exc:
                self._state = "reconnecting"
                self._last_error = str(exc)
                log_event(log, "camera_open_failed", logging.WARNING, camera=self.cfg.name, error=str(exc),
                          retry_s=backoff)
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.backoff_max_s)
                continue
            if not first:
                self._reopens += 1
                log_event(log, "camera_reopened", camera=self.cfg.name, reopens=self._reopens)
            first = False
            reason = self._watch()
            if self._stop.is_set():
                break
            self._state = "reconnecting"
            self._last_error = reason
            log_event(log, "camera_lost", logging.WARNING, camera=self.cfg.name, reason=reason)
            self._pause()
            self._close_camera()
            if self.cfg.driver == "v4l2" and self.cfg.usb_reset and "no frames" in reason:
                if self._usb_reset(self.cfg):
                    log_event(log, "usb_reset", camera=self.cfg.name)
            # A camera that streamed a while restarts the back-off from the shortest wait.
            if self.healthy_once:
                backoff = 0.5
            self._stop.wait(backoff)
            backoff = min(backoff * 2, self.backoff_max_s)

    def _open(self) -> None:
        cam, self._prepared = self._prepared, None
        cam = cam or self._opener(self.cfg)
        try:
            cam.open()
            self._apply_controls(cam)
            cam.start()
        except Exception:
            try:
                cam.close()
            except Exception:
                pass
            raise
        with self._lock:
            self._cam = cam
            self._opened_mono = time.monotonic()  # the watchdog counts from the open
            if self._rec is None:
                self._rec = CameraRecording(cam, self.recorder, read_timeout_s=min(1.0, self.no_frames_s))
                self._rec.start()
            else:
                self._rec.swap_camera(cam)  # a new segment for the reopened camera
        self._state = "streaming"
        log_event(log, "camera_streaming", camera=self.cfg.name, **self._applied)

    def _apply_controls(self, cam: Camera) -> None:
        for name, value in self._controls.items():
            try:
                self._applied[name] = cam.controls.set(name, value)
            except ControlOutOfRange as exc:
                log_event(log, "control_rejected", logging.WARNING, camera=self.cfg.name, control=name,
                          value=value, allowed=exc.hint)
            except (KeyError, NotImplementedError):
                pass

    def _watch(self) -> str:
        """Watch the capture thread until the camera fails or the watchdog fires; returns why."""
        self.healthy_once = False
        rec = self._rec
        assert rec is not None
        started = time.monotonic()
        while not self._stop.wait(self.POLL_S):
            st = rec.stats()
            if st.camera_lost or not rec.alive:
                return f"lost: {st.last_error}"
            age = self._age() or 0.0
            if st.frames_read and st.last_frame_monotonic_ns:
                self.ever_streamed.set()
                if time.monotonic() - started > 2.0 and age < 1.0:
                    self.healthy_once = True
            if age >= self.no_frames_s:
                return f"no frames for {age:.1f} s"
        return "stopped"

    def _pause(self) -> None:
        rec = self._rec
        if rec is not None:
            rec.pause()

    def _close_camera(self) -> None:
        with self._lock:
            cam, self._cam = self._cam, None
        if cam is None:
            return
        try:
            s = cam.stats()
            d, dr, e = self._prev_stats
            self._prev_stats = (d + s.frames_delivered, dr + s.frames_dropped, e + s.errors)
        except Exception:
            pass
        for fn in (cam.stop, cam.close):
            try:
                fn()
            except Exception:
                pass  # a lost camera often fails to stop; it is gone either way

    # ------------------------------------------------------------------ controls and status
    def set_control(self, name: str, value: float) -> float:
        """Apply a control live; it is also kept for the next reopen. Returns the applied value."""
        with self._lock:
            cam = self._cam
            if cam is None:
                raise CameraUnavailable(f"camera {self.cfg.name} is not streaming",
                                        hint="wait for it to reconnect (see status)")
            applied = cam.controls.set(name, value)
            self._controls[name] = value
            self._applied[name] = applied
        log_event(log, "control_applied", camera=self.cfg.name, control=name, asked=value, applied=applied)
        return applied

    def take_longest_read_gap_ms(self) -> float | None:
        """CameraRecording.take_longest_gap_ms of this camera's capture thread (None before it runs)."""
        rec = self._rec
        return None if rec is None else rec.take_longest_gap_ms()

    def status(self) -> CaptureStatus:
        with self._lock:
            cam = self._cam
            s = cam.stats() if cam is not None else None
        d, dr, e = self._prev_stats
        age = self._age()
        return CaptureStatus(
            name=self.cfg.name, state=self._state,
            fps=round(s.fps, 2) if s else 0.0,
            frames_delivered=d + (s.frames_delivered if s else 0),
            frames_dropped=dr + (s.frames_dropped if s else 0),
            errors=e + (s.errors if s else 0),
            reopens=self._reopens,
            last_frame_age_s=None if age is None else round(age, 3),
            exposure_us=self._applied.get("exposure_us"),
            gain_db=self._applied.get("gain_db"),
            frame_rate_hz=self._applied.get("frame_rate_hz"),
            last_error=self._last_error,
            extra=dict(s.extra) if s else {},
        )
