"""CameraRecording: the capture thread (camera.read → recorder.submit) that `courtside record` and
the daemon share. It survives a camera that times out, reports a lost camera instead of dying
silently, and takes a replacement camera after a reopen (the recording goes on in a new segment).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from appliance.log import log_event
from appliance.recording.recorder import Recorder, RecorderStats
from drivers.base import Camera, CameraLost, FrameTimeout

log = logging.getLogger("appliance.recording.service")


@dataclass
class CaptureStats:
    frames_read: int
    timeouts: int
    camera_lost: bool
    last_error: str | None
    last_frame_t_ns: int | None  # sensor time of the newest frame read
    last_frame_monotonic_ns: int | None  # when it arrived (for a watchdog: "no frame for N s")
    recorder: RecorderStats


class CameraRecording:
    """Runs one camera into one Recorder. The camera must be opened and started by the caller."""

    def __init__(self, camera: Camera, recorder: Recorder, read_timeout_s: float = 1.0) -> None:
        self.recorder = recorder
        self.read_timeout_s = read_timeout_s
        self._camera = camera
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._frames = 0
        self._timeouts = 0
        self._lost = False
        self._last_error: str | None = None
        self._last_t_ns: int | None = None
        self._last_mono_ns: int | None = None
        self._longest_gap_ns = 0  # between two frames read, since take_longest_gap_ms last asked

    @property
    def camera(self) -> Camera:
        return self._camera

    def start(self) -> None:
        """Start the recorder (if not yet) and the capture thread."""
        if self.recorder._thread is None:
            self.recorder.start()
        self._start_thread()

    def _start_thread(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"cap-{self.recorder.camera_name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop capturing (the camera stays open; the caller closes it) and close the recorder."""
        self._stop_thread(timeout_s)
        self.recorder.close()

    def pause(self, timeout_s: float = 5.0) -> None:
        """Stop reading but keep the recorder open (before closing a stalled camera); `swap_camera` resumes."""
        self._stop_thread(timeout_s)

    def _stop_thread(self, timeout_s: float) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def swap_camera(self, camera: Camera) -> None:
        """Use a reopened (or another) camera; its frames go to a new segment."""
        self._stop_thread(self.read_timeout_s + 1.0)
        self.recorder.new_segment()
        with self._lock:
            self._camera = camera
            self._lost = False
        log_event(log, "camera_swapped", camera=self.recorder.camera_name)
        self._start_thread()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def seconds_since_last_frame(self) -> float | None:
        last = self._last_mono_ns
        return None if last is None else (time.clock_gettime_ns(time.CLOCK_MONOTONIC) - last) / 1e9

    def take_longest_gap_ms(self) -> float:
        """The longest wait between two frames read since the last call (then starts again): when
        a camera drops frames, this says whether this thread fell behind (longer than the camera's
        buffers last) or the camera itself skipped them."""
        with self._lock:
            gap, self._longest_gap_ns = self._longest_gap_ns, 0
        return gap / 1e6

    def stats(self) -> CaptureStats:
        with self._lock:
            return CaptureStats(self._frames, self._timeouts, self._lost, self._last_error, self._last_t_ns,
                                self._last_mono_ns, self.recorder.stats())

    def _run(self) -> None:
        camera = self._camera
        while not self._stop.is_set():
            try:
                frame = camera.read(self.read_timeout_s)
            except FrameTimeout:
                with self._lock:
                    self._timeouts += 1
                continue
            except CameraLost as exc:
                with self._lock:
                    self._lost = True
                    self._last_error = str(exc)
                log_event(log, "camera_lost", logging.ERROR, camera=self.recorder.camera_name, error=str(exc),
                          hint="the supervisor reopens it and calls swap_camera")
                return
            except Exception as exc:  # a driver bug must not kill the recording silently
                with self._lock:
                    self._last_error = repr(exc)
                log.error("capture_error", exc_info=True, extra={"camera": self.recorder.camera_name})
                time.sleep(0.1)
                continue
            self.recorder.submit(frame)
            now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
            with self._lock:
                self._frames += 1
                self._last_t_ns = frame.t_ns
                if self._last_mono_ns is not None:
                    self._longest_gap_ns = max(self._longest_gap_ns, now - self._last_mono_ns)
                self._last_mono_ns = now
