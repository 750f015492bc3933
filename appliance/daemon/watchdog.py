"""One camera's capture loop with its watchdog: read frames, hand them to the recorder, and when the
camera stops delivering (no frame for N s, or it is lost) close it, reset its USB port if it is a
USB camera, and reopen it with exponential back-off. Recording goes on in a new segment.

Capture never waits on anything downstream: the sink's `submit` must not block (the recorder has
its own bounded queue and reports its depth).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from appliance.config import CameraConfig
from appliance.log import log_event
from drivers.base import Camera, CameraError, CameraLost, CameraUnavailable, ControlOutOfRange, Frame, FrameTimeout

log = logging.getLogger("courtside.daemon.capture")

Opener = Callable[[CameraConfig], Camera]


class FrameSink(Protocol):
    """Where frames go (the recorder). Both calls return at once."""

    def submit(self, camera: str, frame: Frame) -> None: ...

    def camera_restarted(self, camera: str, reason: str) -> None: ...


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
    extra: dict[str, Any] = field(default_factory=dict)


def default_opener(cam_cfg: CameraConfig) -> Camera:
    from drivers.factory import open_camera  # the product's drivers; imported only when running

    return open_camera(cam_cfg)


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
    """Owns one Camera; thread-safe status and controls."""

    def __init__(self, cfg: CameraConfig, sink: FrameSink, *, no_frames_s: float = 5.0,
                 backoff_max_s: float = 30.0, opener: Opener = default_opener,
                 usb_reset: Callable[[CameraConfig], bool] = default_usb_reset) -> None:
        self.cfg = cfg
        self.sink = sink
        self.no_frames_s = no_frames_s
        self.backoff_max_s = backoff_max_s
        self._opener = opener
        self._usb_reset = usb_reset
        self._cam: Camera | None = None
        self._lock = threading.RLock()  # guards _cam and its controls (drivers are not all thread-safe)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._state = "starting"
        self._last_frame_mono: float | None = None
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
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"capture-{self.cfg.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self._close_camera()
        self._state = "stopped"

    @property
    def healthy(self) -> bool:
        age = self._age()
        return self._state == "streaming" and age is not None and age < self.no_frames_s

    def _age(self) -> float | None:
        last = self._last_frame_mono
        return None if last is None else time.monotonic() - last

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
                self.sink.camera_restarted(self.cfg.name, self._last_error or "reopened")
                log_event(log, "camera_reopened", camera=self.cfg.name, reopens=self._reopens)
            first = False
            self._last_frame_mono = time.monotonic()  # the watchdog counts from the open
            reason = self._stream()
            if self._stop.is_set():
                break
            self._state = "reconnecting"
            self._last_error = reason
            log_event(log, "camera_lost", logging.WARNING, camera=self.cfg.name, reason=reason)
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
        cam = self._opener(self.cfg)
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

    def _stream(self) -> str:
        """Read until the camera fails or the watchdog fires; returns why it stopped."""
        self.healthy_once = False
        started = time.monotonic()
        while not self._stop.is_set():
            cam = self._cam
            if cam is None:
                return "closed"
            try:
                frame = cam.read(timeout_s=min(1.0, self.no_frames_s))
            except FrameTimeout:
                age = self._age() or 0.0
                if age >= self.no_frames_s:
                    return f"no frames for {age:.1f} s"
                continue
            except CameraLost as exc:
                return f"lost: {exc}"
            except CameraError as exc:
                return f"error: {exc}"
            except Exception as exc:  # a driver bug must not end capture: log it and reopen
                log.error("capture_read_failed", exc_info=True, extra={"camera": self.cfg.name})
                return f"driver error: {exc!r}"
            now = time.monotonic()
            self._last_frame_mono = now
            self.ever_streamed.set()
            if now - started > 2.0:
                self.healthy_once = True
            self.sink.submit(self.cfg.name, frame)
        return "stopped"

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
        )
