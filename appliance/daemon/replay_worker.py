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

Each clip handed to the renderer is also kept on disk beside it (NNNNNN_replay.job.json) until it
is written or has failed: a clip that a stop (or a kill) abandoned is rendered by the next start
(`resume`). A clip whose renderer died under it is not kept: it may be what killed it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing as mp
import os
import queue
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np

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


JOB_SUFFIX = ".job.json"


def job_path(clip_path: str | Path) -> Path:
    """Where a clip's job is kept until the clip is written: NNNNNN_replay.mp4 -> NNNNNN_replay.job.json."""
    return Path(clip_path).with_suffix(JOB_SUFFIX)


def save_job(job_id: int, inp: Any, path: str, settings: Any) -> None:
    """Keep what the clip needs on disk (written whole, then renamed into place)."""
    doc = {"id": job_id, "path": str(path), "settings": dataclasses.asdict(settings),
           "input": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in dataclasses.asdict(inp).items()}}
    target = job_path(path)
    tmp = target.with_name(target.name + ".tmp")
    tmp.write_text(json.dumps(doc))
    os.replace(tmp, target)


def load_jobs(out_dir: str | Path) -> list[tuple[int, Any, str, Any]]:
    """The clips a stop left unwritten, oldest first, as (id, ReplayInput, path, ReplaySettings);
    a job file that cannot be read is logged and removed."""
    from appliance.outputs.replay import ReplayInput, ReplaySettings

    jobs = []
    for f in sorted(Path(out_dir).glob("*" + JOB_SUFFIX)):
        try:
            doc = json.loads(f.read_text())
            raw = dict(doc["input"])
            raw["t_ns"] = np.asarray(raw["t_ns"], np.int64)
            raw["xyz_mm"] = np.asarray(raw["xyz_mm"], float)
            raw["ci95_mm"] = tuple(raw["ci95_mm"])
            jobs.append((int(doc["id"]), ReplayInput(**raw), str(doc["path"]), ReplaySettings(**doc["settings"])))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log_event(log, "replay_job_unreadable", logging.WARNING, path=str(f), error=repr(exc))
            f.unlink(missing_ok=True)
    return jobs


def _drop_job(path: str) -> None:
    try:
        job_path(path).unlink(missing_ok=True)
    except OSError as exc:
        log_event(log, "replay_job_not_removed", logging.WARNING, path=path, error=str(exc))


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
        _drop_job(item[2])  # written or failed: nothing left to resume


class ReplayRenderer:
    """Clips on one renderer process, the newest call's first; `submit` returns at once.

    The renderer is handed one clip at a time, and the clips waiting meanwhile stay here: when
    calls come faster than their clips render (a busy rally, the clips a restart resumed), the
    replay of the call just made is the one the referee and the broadcast want, so it goes next,
    and the older ones follow when there is time. A waiting clip's job file is on disk already,
    so a stop loses none of them."""

    def __init__(self, deliver: Callable[[dict[str, Any]], None], extra_nice: int = REPLAY_EXTRA_NICE,
                 logging_setup: tuple[str, dict[str, str] | None] | None = None) -> None:
        self._deliver = deliver
        self.extra_nice = extra_nice
        self.logging_setup = logging_setup  # setup_logging's (level, module levels) for the renderer
        self._ctx = mp.get_context("spawn")
        self._proc: Any = None
        self._jobs: Any = None
        self._results: Any = None
        self._in_flight: dict[int, str] = {}  # job id -> clip path, sent and not answered, for a renderer that dies
        self._waiting: list[tuple[int, Any, str, Any]] = []  # not sent yet, oldest first: the newest goes next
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

    def submit(self, job_id: int, inp: Any, path: str, settings: Any, saved: bool = False) -> None:
        """Hand a clip to the renderer; `saved`: its job file is on disk already (resume)."""
        with self._lock:
            self._start_locked()
            if not self._inline:
                try:
                    if not saved:
                        save_job(job_id, inp, path, settings)
                except OSError as exc:  # the clip is still made; only a stop before it would lose it
                    log_event(log, "replay_job_not_saved", logging.WARNING, id=job_id, error=str(exc))
                self._waiting.append((job_id, inp, path, settings))
                self._feed_locked()
                return
        self._render_here((job_id, inp, path, settings))

    def _render_here(self, job: tuple[int, Any, str, Any]) -> None:
        """A clip rendered in this process (no renderer process can be started)."""
        msg = render_message(*job)
        _drop_job(job[2])  # rendered here: its job file must not bring it back at every start
        self._deliver(msg)

    def _feed_locked(self) -> None:
        """Hand the newest waiting clip to the renderer once it has none in hand."""
        if self._in_flight or not self._waiting or self._stop.is_set():
            return
        self._start_locked()
        if self._inline or self._proc is None:
            return
        job_id, inp, path, settings = self._waiting.pop()
        self._in_flight[job_id] = path
        self._jobs.put((job_id, inp, path, settings))

    def resume(self, out_dir: str | Path) -> list[int]:
        """Render the clips an earlier run handed over and did not finish (their job files);
        returns their ids. Their messages come as any clip's."""
        jobs = load_jobs(out_dir)
        for job_id, inp, path, settings in jobs:
            log_event(log, "replay_resumed", id=job_id, path=path)
            self.submit(job_id, inp, path, settings, saved=True)
        return [j[0] for j in jobs]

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
                self._in_flight.pop(int(msg["id"]), None)
                self._feed_locked()
            self._deliver(msg)

    def _lost(self, proc: Any) -> None:
        """The renderer died (killed, out of memory): its clips are reported failed; the next
        clip starts a fresh one."""
        if self._stop.is_set():
            return
        with self._lock:
            lost, self._in_flight = dict(sorted(self._in_flight.items())), {}
            if self._proc is proc:
                self._proc = None
        log_event(log, "replay_renderer_died", logging.ERROR, exitcode=proc.exitcode, clips=len(lost))
        for job_id, path in lost.items():
            _drop_job(path)  # not tried again at the next start: it may be what killed the renderer
            self._deliver({"id": job_id, "stage": "replay_failed", "error": f"the replay renderer died (exit {proc.exitcode})",
                           "hint": "the next clip gets a fresh renderer; see the log"})
        with self._lock:  # the clips still waiting get a fresh renderer now ...
            self._feed_locked()
            stranded, self._waiting = (self._waiting, []) if self._inline else ([], self._waiting)
        for job in reversed(stranded):  # ... or, where none can be started any more, are rendered here
            self._render_here(job)

    def close(self, timeout_s: float = 1.0) -> None:
        """Stop the renderer: a clip being rendered, or waiting, is abandoned; its job file stays
        for `resume` at the next start."""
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
