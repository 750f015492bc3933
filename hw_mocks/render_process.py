"""A mock camera's sensor on its own process: the CourtWorld renders its frames there.

A real camera exposes and reads out its frames in hardware; the capture thread only collects them.
Rendered in the capture thread, a mock frame costs ~5 ms of Python and numpy under the GIL, and two
mock cameras in one process top out at ~150 frames/s together (measured on the 2-core machine,
2026-12-17: one alone renders 185/s, two threads 75/s each). At 2 x 50 fps that left the daemon's
capture threads no room on a slow day, and they fell behind the sensors' buffers. Here each
camera's world renders on its own process into shared memory, and the reading thread waits on a
pipe, not on the GIL.

The process builds its own world from a picklable factory; it must make the same world as the
camera's own (the parent keeps that one for its truth and its info). Frames are identical to
rendering in-process: the same world, times, controls and random streams. The processes fork from
a multiprocessing fork server that has the renderer imported (a spawned interpreter needed ~1-2 s
to import it and build its world; a fork from the server ~0.3 s); the server starts as a fresh
interpreter, so no process full of capture threads is forked.

A sensor exposes its next frame while the host handles the last one: after each frame the camera
asks for the next one it expects (`prefetch`), and the process renders it while the capture thread
pushes the last frame on. Rendering on demand only, a capture thread that had fallen behind caught
up at 1/(render + its own work) frames a second instead of 1/max(render, its own work), and on a
slow CI machine (2026-12-22) a camera fell its 32 buffers behind with no read waiting over 50 ms.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
from multiprocessing import shared_memory
from typing import Any, Callable

import numpy as np

from appliance.log import log_event
from drivers.base import CameraLost

log = logging.getLogger("courtside.hw_mocks.render_process")

READY_TIMEOUT_S = 60.0  # spawning Python, importing numpy/cv2 and building a world: ~1-3 s
# A real camera's sensor never waits for the host's CPU; a mock one renders on it. Its process runs
# this many nice steps above its parent where it may (root, or CAP_SYS_NICE), so a busy host (a CI
# machine's other jobs, the analysis in its bursts) starves the product, never its cameras.
SENSOR_PRIORITY_STEPS = 5


def _child_main(make_world: Callable[[], Any], shm_name: str, shape: tuple[int, int], warm: tuple[float, float],
                conn: Any) -> None:
    shm = shared_memory.SharedMemory(name=shm_name)
    out: np.ndarray | None = None
    raise_priority(SENSOR_PRIORITY_STEPS)
    try:
        world = make_world()
        # the world's static layers (per exposure and gain) and noise bank are built on the first
        # render: do it before "ready", at the controls the camera starts with
        world.render(0, warm[0], warm[1], np.random.default_rng(0))
        out = np.ndarray(shape, dtype=np.uint8, buffer=shm.buf)
        conn.send(("ready", None))
        while True:
            try:
                msg = conn.recv()
            except EOFError:  # the camera's process is gone
                return
            if msg is None:
                return
            t_ns, exposure_us, gain_db, seed = msg
            try:
                img = world.render(t_ns, exposure_us, gain_db, np.random.default_rng(seed))
                out[...] = img
                conn.send(("ok", None))
            except Exception as exc:  # reported to the reader, which raises it
                conn.send(("error", repr(exc)))
    finally:
        del out  # the view must go before the segment closes
        shm.close()


def raise_priority(steps: int, who: int = 0) -> None:
    """Process (or Linux thread id) `who`, 0 this one, `steps` nice levels above where it is; left
    as it is where that is not allowed (an unprivileged user)."""
    import os

    try:
        os.setpriority(os.PRIO_PROCESS, who, max(-20, os.getpriority(os.PRIO_PROCESS, who) - steps))
    except OSError:
        pass


def _context() -> Any:
    """Fork from a server that has imported the renderer (numpy, OpenCV, SciPy: most of a new
    sensor's start-up); the server itself starts fresh, so nothing forks the capture threads."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["hw_mocks.presets", "hw_mocks.render_process"])
    return ctx


def prestart() -> None:
    """Start the fork server now (~1 s: a new interpreter importing the renderer), so that the
    first sensor made later starts in a fraction of that. Optional: the first start() does it."""
    from multiprocessing import forkserver

    _context()
    forkserver.ensure_running()


class RenderProcess:
    """Renders one world's frames on a process of its own; `render` blocks until the frame is there."""

    def __init__(self, make_world: Callable[[], Any], width: int, height: int, name: str = "mock",
                 warm: tuple[float, float] = (2000.0, 0.0)) -> None:
        """warm: the (exposure_us, gain_db) the first frames will have (their layers are built first)."""
        self.name = name
        self.shape = (int(height), int(width))
        self._make_world = make_world
        self._warm = (float(warm[0]), float(warm[1]))
        self._lock = threading.Lock()  # one frame in flight
        self._ahead: tuple[Any, ...] | None = None  # the request the process is rendering ahead, unanswered
        self._shm: shared_memory.SharedMemory | None = None
        self._proc: Any = None
        self._conn: Any = None
        self._ready = False
        self._closed = False  # close() is final: no process is spawned after it (interpreter exit)

    def start(self) -> None:
        """Start the process (it builds its world meanwhile); returns at once."""
        if self._proc is not None:
            return
        if self._closed:
            raise self._stopped()
        ctx = _context()
        parent, child = ctx.Pipe()  # first: dropped connections close themselves if the segment fails
        shm = shared_memory.SharedMemory(create=True, size=self.shape[0] * self.shape[1])
        proc = ctx.Process(target=_child_main, args=(self._make_world, shm.name, self.shape, self._warm, child),
                           name=f"sensor-{self.name}", daemon=True)
        try:
            proc.start()
        except BaseException:
            child.close()
            self._release(parent, shm)
            raise
        child.close()
        self._proc, self._conn, self._shm = proc, parent, shm
        log_event(log, "mock_sensor_process_started", camera=self.name, pid=proc.pid)

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Block until the world is built; raises CameraLost if the process does not come up."""
        self.start()
        with self._lock:
            if self._ready:
                return
            if self._conn is None:  # closed meanwhile
                raise self._stopped()
            if not self._conn.poll(timeout_s):
                raise CameraLost(f"mock camera {self.name}: its sensor process did not start in {timeout_s:g} s",
                                 hint="the machine may be overloaded; see the log")
            self._expect("ready")
            self._ready = True

    def render(self, t_ns: int, exposure_us: float, gain_db: float, seed: Any) -> np.ndarray:
        """The frame at world time t_ns, owned by the caller (the one rendered ahead, if it is that)."""
        if not self._ready:
            self.wait_ready()
        request = (int(t_ns), float(exposure_us), float(gain_db), list(seed))
        with self._lock:
            if self._conn is None:  # closed meanwhile
                raise self._stopped()
            ahead, self._ahead = self._ahead, None
            if ahead is not None:
                self._expect("ok")  # the process is free again, and the shared frame is the one ahead
            if ahead != request:  # the camera skipped a frame or changed a control: render this one
                try:
                    self._conn.send(request)
                except (BrokenPipeError, OSError):
                    raise self._lost() from None
                self._expect("ok")
            assert self._shm is not None
            return np.ndarray(self.shape, dtype=np.uint8, buffer=self._shm.buf).copy()

    def prefetch(self, t_ns: int, exposure_us: float, gain_db: float, seed: Any) -> None:
        """Start rendering the frame the camera will most likely ask for next; returns at once. The
        next `render` takes it if it asks for that frame, else waits for it and renders its own."""
        if not self._ready:
            return
        request = (int(t_ns), float(exposure_us), float(gain_db), list(seed))
        with self._lock:
            if self._conn is None or self._ahead is not None:
                return
            try:
                self._conn.send(request)
            except (BrokenPipeError, OSError):
                return  # the next render finds the process gone and says so
            self._ahead = request

    def _expect(self, what: str) -> None:
        try:
            kind, detail = self._conn.recv()
        except (EOFError, OSError):
            raise self._lost() from None
        if kind == "error":
            raise RuntimeError(f"mock camera {self.name}: rendering failed in its sensor process: {detail}")
        if kind != what:
            raise RuntimeError(f"mock camera {self.name}: sensor process said {kind!r}, expected {what!r}")

    def _lost(self) -> CameraLost:
        """The process is gone (called with the lock held): free it, so that the next open starts
        a new one, as replugging a camera would."""
        code = self._end(self._proc, 1.0)
        self._release(self._conn, self._shm)
        self._proc = self._conn = self._shm = None
        self._ready = False
        self._ahead = None
        log_event(log, "mock_sensor_process_lost", logging.ERROR, camera=self.name, exitcode=code)
        return CameraLost(f"mock camera {self.name}: its sensor process ended (exit code {code})",
                          hint="close and open the camera again (that starts a new one); see the log for why it ended")

    def _stopped(self) -> CameraLost:
        return CameraLost(f"mock camera {self.name}: its sensor process was stopped",
                          hint="make a new MockCamera to stream again")

    @staticmethod
    def _end(proc: Any, wait_s: float) -> int | None:
        """Wait for the process to end, terminate it if it does not; its exit code."""
        if proc is None:
            return None
        proc.join(wait_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
        return proc.exitcode

    @staticmethod
    def _release(conn: Any, shm: shared_memory.SharedMemory | None) -> None:
        if conn is not None:
            conn.close()
        if shm is not None:
            shm.close()
            shm.unlink()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def close(self) -> None:
        """Stop the process and free the shared frame."""
        with self._lock:
            proc, conn, shm = self._proc, self._conn, self._shm
            self._proc = self._conn = self._shm = None
            self._ready = False
            self._closed = True
            self._ahead = None
        if conn is not None:
            try:
                conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        self._end(proc, 5.0)
        self._release(conn, shm)
