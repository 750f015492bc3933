"""Simulated hardware for cameras with `driver = "mock"` (`make demo`, the e2e tests).

The daemon imports this only for a mock camera. One MockCamera per camera name is kept for the
life of the process, so a reopen after an unplug continues the same synthetic world on the same
clock, like a real camera that comes back. Every mock camera shares one world clock origin
(`sim.world_t0_ns`, or the moment the first one was made), so two viewpoints of the same seed see
the same rally at the same instant.

`write_sim_calibration` is what an installer does at the court: intrinsics from a board in the
lab (good to a few tenths of a percent), then court marks clicked with 0.5 px noise on the
camera's image. The true pose of the simulated camera is never used.
"""

from __future__ import annotations

import functools
import logging
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from appliance.config import CameraConfig
from appliance.log import log_event
from drivers.base import monotonic_ns

log = logging.getLogger("courtside.daemon.sim")

CLICK_NOISE_PX = 0.5
BOARD_FOCAL_ERROR = 0.003  # relative error of f from a lab board calibration
BOARD_K1_ERROR = 0.003

def sim_world(cam: CameraConfig, as_calibrated: bool = False) -> Any:
    """The CourtWorld a mock camera shows (same arguments everywhere, so calibration and camera
    agree); `as_calibrated`: as it stood when its calibration was made, before any knock (sim.knock_deg)."""
    import dataclasses

    from hw_mocks.presets import make_world
    from hw_mocks.scene import CourtWorld

    world = make_world(cam.sim.preset, cam.sim.seed, camera=cam.sim.viewpoint, period_s=cam.sim.period_s,
                       width=cam.width, height=cam.height)
    if cam.sim.knock_deg and not as_calibrated:
        world = CourtWorld(dataclasses.replace(world.config, camera=world.camera.tilted(cam.sim.knock_deg)))
    return world


@dataclass(frozen=True)
class TruthBounce:
    """A shot's first court contact (the one aimed near the line), on the cameras' sensor clock."""

    t_ns: int  # CLOCK_MONOTONIC, comparable with frame and trigger times
    x_mm: float
    y_mm: float
    distance_to_line_mm: float
    seen_by: tuple[str, ...] = ()  # mock cameras whose image holds the ball around the contact


SEEN_S = 0.1  # the ball's centre must be in the image this long before and after the contact


def ball_seen(world: Any, flight: Any, t_contact_s: float, seen_s: float = SEEN_S, fps: float = 50.0) -> bool:
    """Whether `world`'s camera sees the ball's centre at every frame within seen_s of the contact."""
    from hw_mocks.presets import ball_in_view

    k = np.arange(1, int(np.ceil(seen_s * fps)) + 1) / fps
    return ball_in_view(world.camera, flight, np.concatenate([t_contact_s - k, [t_contact_s], t_contact_s + k]))


class SimCameras:
    """The mock cameras of one process, by name; `opener` plugs into CaptureService."""

    def __init__(self, world_t0_ns: int = 0, buffers: int | None = None) -> None:
        """buffers: frames each mock sensor holds for a slow reader; None: each camera's `buffers`."""
        self._t0 = int(world_t0_ns) or None
        self.buffers = buffers
        self._cams: dict[str, Any] = {}
        self._lock = threading.Lock()

    def opener(self, cam: CameraConfig) -> Any:
        """The (not yet opened) MockCamera for `cam`: the same instance on every reopen."""
        from hw_mocks.camera import MockCamera

        with self._lock:
            mock = self._cams.get(cam.name)
            if mock is None:
                if self._t0 is None:
                    self._t0 = int(cam.sim.world_t0_ns) or monotonic_ns()
                # Its frames render on a process of their own, which also builds the world's
                # static layers and noise bank before the camera opens (hw_mocks.render_process).
                mock = MockCamera(sim_world(cam), name=cam.name, fps=cam.fps, exposure_us=cam.exposure_us,
                                  gain_db=cam.gain_db, realtime=True, world_t0_ns=self._t0,
                                  buffers=self.buffers or cam.buffers, world_factory=functools.partial(sim_world, cam))
                self._cams[cam.name] = mock
                log_event(log, "mock_camera_made", camera=cam.name, preset=cam.sim.preset, seed=cam.sim.seed,
                          viewpoint=cam.sim.viewpoint, world_t0_ns=self._t0)
            return mock

    def close(self) -> None:
        """Stop the mock cameras' sensor processes (their worlds stay for the truth)."""
        with self._lock:
            cams = list(self._cams.values())
        for mock in cams:
            mock.shutdown()

    @property
    def world_t0_ns(self) -> int | None:
        return self._t0

    def camera(self, name: str) -> Any:
        return self._cams[name]

    def bounces(self, t0_ns: int, t1_ns: int) -> list[TruthBounce]:
        """Each shot's first contact between two sensor times, with the cameras that see it."""
        return truth_bounces({n: c.world for n, c in self._cams.items()}, int(self._t0 or 0), t0_ns, t1_ns)


def truth_bounces(worlds: dict[str, Any], world_t0_ns: int, t0_ns: int, t1_ns: int) -> list[TruthBounce]:
    """The first contact of each shot between two sensor times (the worlds show one rally from
    several viewpoints), and which of them see it."""
    out: list[TruthBounce] = []
    if not worlds:
        return out
    ref = next(iter(worlds.values()))
    for f in ref.flights_between((t0_ns - world_t0_ns) / 1e9, (t1_ns - world_t0_ns) / 1e9):
        if not f.bounces:
            continue
        b = f.bounces[0]
        t_ns = world_t0_ns + int(round(b.t_s * 1e9))
        if not t0_ns <= t_ns <= t1_ns or any(x.t_ns == t_ns for x in out):
            continue
        by = tuple(n for n, w in worlds.items() if ball_seen(w, f, b.t_s, fps=w.config.fps))
        out.append(TruthBounce(t_ns, float(b.x_mm), float(b.y_mm), float(b.y_mm), by))
    return sorted(out, key=lambda b: b.t_ns)


def calibration_rng(cam: CameraConfig, seed: int = 0) -> np.random.Generator:
    """The installer's clicks and lab-board errors for one camera: each camera its own draws (with
    one stream for all, two cameras of a rally had the same focal and k1 errors, which no two real
    calibrations share and which the fusion of their calls then could not average out)."""
    return np.random.default_rng([cam.sim.seed, seed, 0xCA1, zlib.crc32(cam.name.encode())])


def write_sim_calibration(cam: CameraConfig, path: str | Path, seed: int = 0, world: Any = None) -> Any:
    """Calibrate a mock camera as an installer would and save calib.json; returns the Calibration."""
    from appliance.analysis.calibration import calibrate_from_marks, marks_from_json

    world = world or sim_world(cam, as_calibrated=True)
    rng = calibration_rng(cam, seed)
    doc = world.marks(CLICK_NOISE_PX, rng, include_intrinsics=True)
    K = np.array(doc["intrinsics"]["K"], float)
    aspect = K[1, 1] / K[0, 0]
    K[0, 0] *= 1 + rng.normal(0, BOARD_FOCAL_ERROR)
    K[1, 1] = K[0, 0] * aspect
    dist = np.array(doc["intrinsics"]["dist"], float)
    dist[0] += rng.normal(0, BOARD_K1_ERROR)
    doc["intrinsics"] = {"K": K.tolist(), "dist": dist.tolist()}
    cal = calibrate_from_marks(marks_from_json(doc), refine=("f", "k1"), expected_image_size=(cam.width, cam.height))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cal.save(path)
    log_event(log, "sim_calibration_written", camera=cam.name, path=str(path), marks=len(doc["marks"]),
              rms_px=round(cal.rms_px, 3))
    return cal


_default: SimCameras | None = None


def default_sim() -> SimCameras:
    """The process-wide registry the daemon's default opener uses for mock cameras."""
    global _default
    if _default is None:
        _default = SimCameras()
    return _default


class SimButtonBridge:
    """trigger.port = "sim": the virtual button box (hw_mocks) on a pty inside the daemon, with the
    real ButtonBridge on its tty; `press()` presses its button (the daemon's `press` for tests)."""

    def __init__(self, bridge_factory: Any, directory: str | None = None) -> None:
        import tempfile

        from hw_mocks.button_box import VirtualButtonBox

        # the box's link lives in a directory of its own, removed with the box when it was made here
        self._own_dir = None if directory else tempfile.mkdtemp(prefix="courtside-sim-box-")
        self.box = VirtualButtonBox(directory or self._own_dir)
        self.bridge = bridge_factory(self.box.path)
        log_event(log, "sim_button_box", path=self.box.path)

    def start(self) -> None:
        self.box.start()
        self.bridge.start()

    def stop(self) -> None:
        self.bridge.stop()
        self.box.stop()
        if self._own_dir is not None:
            import shutil

            shutil.rmtree(self._own_dir, ignore_errors=True)

    def press(self, hold_ms: int = 60) -> None:
        self.box.press(hold_ms=hold_ms)

    def set_led(self, pattern: str) -> None:
        self.bridge.set_led(pattern)

    def status(self) -> Any:
        return self.bridge.status()


class SimConsole:
    """console.port = "sim": the console on a pty whose tty (logged, and in status) a terminal
    program opens: `picocom /dev/pts/N`."""

    def __init__(self, console_factory: Any) -> None:
        from hw_mocks.console_pty import ConsolePty

        self.pty = ConsolePty()
        self.console = console_factory(self.pty.master_fd)
        self.tty_path = self.pty.tty_path
        log_event(log, "sim_console", tty=self.tty_path)

    def start(self) -> None:
        self.console.start()

    def stop(self) -> None:
        self.console.stop()
        self.pty.close()

    def write(self, data: bytes) -> None:
        self.console.write(data)
