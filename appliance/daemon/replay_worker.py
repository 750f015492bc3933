"""Replay clips rendered on their own process, below the analysis's CPU priority.

A 1080p replay takes several seconds of CPU; rendered in the analysis process after the verdict, it
made the next trigger wait for it (the daemon bench: press -> console grew from 2.4 to 5.5 s over
six shots of a rally). Here the analysis process hands the clip's inputs to a renderer process
and goes on with the next trigger; the renderer runs `extra_nice` steps below it, so on a busy
box the verdicts get the cores first and the clips come when there is time.

Messages go back through `deliver` (from a reader thread), as the analysis worker's own:

    {"id", "stage": "replay", "path", "render_ms", "frames"}   the clip is written
    {"id", "stage": "replay_failed", "error", "hint"}          it is not (the verdict stands)

If the renderer process cannot be started (no /dev/shm, a sandbox), clips are rendered in the
calling process, as before, and the log says so.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import threading
from typing import Any, Callable

from appliance.log import log_event

log = logging.getLogger("courtside.daemon.replay")

REPLAY_EXTRA_NICE = 9  # on top of the analysis process's own (analysis.nice 10 -> 19)


def render_message(job_id: int, inp: Any, path: str, settings: Any) -> dict[str, Any]:
    """Render one clip and say how it went, as a message; never raises for a clip that fails."""
    from appliance.errors import CourtsideError
    from appliance.outputs.replay import render_replay

    try:
        res = render_replay(inp, path, settings)
    except CourtsideError as exc:
        return {"id": job_id, "stage": "replay_failed", "error": str(exc), "hint": exc.hint}
    except Exception as exc:  # a clip must never take the verdicts down with it
        log.error("replay_failed", exc_info=True)
        return {"id": job_id, "stage": "replay_failed", "error": repr(exc), "hint": "see the daemon's log"}
    return {"id": job_id, "stage": "replay", "path": str(res.path), "render_ms": round(res.render_ms, 1),
            "frames": res.frames}


def _renderer_main(jobs: "mp.Queue[Any]", results: "mp.Queue[Any]", extra_nice: int,
                   logging_setup: tuple[str, dict[str, str] | None] | None, parent: int) -> None:
    from appliance.analysis.fitpool import die_with_parent

    die_with_parent(parent=parent)
    try:
        os.nice(extra_nice)
    except OSError:
        pass
    if logging_setup is not None:
        from appliance.log import setup_logging

        setup_logging(*logging_setup)
    import appliance.outputs.replay  # noqa: F401  (the imports a first clip would pay for)

    while True:
        item = jobs.get()
        if item is None:
            return
        results.put(render_message(*item))


class ReplayRenderer:
    """Clips in order on one renderer process; `submit` returns at once."""

    def __init__(self, deliver: Callable[[dict[str, Any]], None], extra_nice: int = REPLAY_EXTRA_NICE,
                 logging_setup: tuple[str, dict[str, str] | None] | None = None) -> None:
        self._deliver = deliver
        self.extra_nice = extra_nice
        self.logging_setup = logging_setup  # setup_logging's (level, module levels) for the renderer
        self._ctx = mp.get_context("spawn")
        self._proc: Any = None
        self._jobs: Any = None
        self._results: Any = None
        self._in_flight: set[int] = set()  # job ids sent and not answered, for a renderer that dies
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._inline = False  # the renderer process could not be started

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def start(self) -> None:
        """Start the renderer now (a first clip would otherwise wait for it)."""
        with self._lock:
            self._start_locked()

    def _start_locked(self) -> None:
        if self._inline or (self._proc is not None and self._proc.is_alive()):
            return
        try:
            self._jobs, self._results = self._ctx.Queue(), self._ctx.Queue()
            # daemonic: it ends with the analysis process, whatever it was rendering
            args = (self._jobs, self._results, self.extra_nice, self.logging_setup, os.getpid())
            self._proc = self._ctx.Process(target=_renderer_main, args=args, name="courtside-replay", daemon=True)
            self._proc.start()
        except (OSError, ValueError, RuntimeError, AssertionError) as exc:
            self._inline = True
            self._proc = None
            log_event(log, "replay_renderer_unavailable", logging.WARNING, error=repr(exc),
                      fallback="clips are rendered in the analysis process, after each verdict")
            return
        threading.Thread(target=self._read, args=(self._proc, self._results), name="replay-results", daemon=True).start()
        log_event(log, "replay_renderer_started", pid=self._proc.pid, extra_nice=self.extra_nice)

    def submit(self, job_id: int, inp: Any, path: str, settings: Any) -> None:
        with self._lock:
            self._start_locked()
            if not self._inline:
                self._in_flight.add(job_id)
                self._jobs.put((job_id, inp, path, settings))
                return
        self._deliver(render_message(job_id, inp, path, settings))

    def _read(self, proc: Any, results: Any) -> None:
        while not self._stop.is_set():
            try:
                msg = results.get(timeout=0.2)
            except queue.Empty:
                if not proc.is_alive():
                    self._lost(proc)
                    return
                continue
            except (EOFError, OSError):
                self._lost(proc)
                return
            with self._lock:
                self._in_flight.discard(int(msg["id"]))
            self._deliver(msg)

    def _lost(self, proc: Any) -> None:
        """The renderer died (killed, out of memory): its clips are reported failed; the next
        clip starts a fresh one."""
        if self._stop.is_set():
            return
        with self._lock:
            lost, self._in_flight = sorted(self._in_flight), set()
            if self._proc is proc:
                self._proc = None
        log_event(log, "replay_renderer_died", logging.ERROR, exitcode=proc.exitcode, clips=len(lost))
        for job_id in lost:
            self._deliver({"id": job_id, "stage": "replay_failed", "error": f"the replay renderer died (exit {proc.exitcode})",
                           "hint": "the next clip gets a fresh renderer; see the log"})

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the renderer: a clip being rendered is abandoned (its .part file stays behind)."""
        self._stop.set()
        with self._lock:
            proc = self._proc
            self._proc = None
        if proc is not None:
            try:
                self._jobs.put_nowait(None)
            except Exception:
                pass
            proc.join(timeout_s)
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)
