"""The analysis worker: its own process at lower CPU priority, so capture and recording never wait
for decoding, detection or fitting. Jobs go in one at a time (the queue of waiting triggers lives
in the supervisor, where it can be reported and a job cancelled); results come back as messages:

    {"id", "stage": "measured", "result": {...}}   once the verdict is known (announce it now)
    {"id", "stage": "replay", "path", "render_ms"}  once the replay clip is written (replay_worker:
                                                    it may come after the job's "done")
    {"id", "stage": "replay_failed", "error", "hint"}  the clip could not be written
    {"id", "stage": "window", "clips", "calibrations", "measure"[, "errors"], "ms"}
                                                    the call's footage kept (pipeline.keep_window)
    {"id", "stage": "error", "error", "hint"}       the job failed; the worker goes on
    {"id": -1, "stage": "restarted"}                a fresh process replaced a dead one
    {"id": -1, "stage": "clips_resumed", "ids": [...]}  clips an earlier process left unwritten,
                                                    rendering now (replay_worker.resume)
    {"id", "stage": "outputs", "usage": {...}}      the outputs directory's size after each job (and
                                                    at start, id -1), the oldest calls' files pruned
                                                    to keep it under outputs.max_mb (retention)
    {"id": -1, "stage": "line_check", "cameras", "limit_mm", "wall_time", "ms"}  between calls: each
                                                    camera's line on the live recording (every
                                                    analysis.line_check_every_s; after a call it
                                                    comes with the call's id, pipeline.check_lines)
    {"id", "stage": "calibrations", "cameras": {name: {...}}}  whether each camera's calibration
                                                    can measure its frames (calibration_state), at
                                                    the same moments: a file replaced by a new
                                                    calibration, removed or broken is seen; the
                                                    first comes once the process is warm
                                                    (AnalysisWorker.ready)
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing as mp
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from appliance.config import Config
from appliance.log import log_event

log = logging.getLogger("courtside.daemon.analysis")
# the first idle line check: once the cameras have recorded its window (pipeline.IDLE_CHECK_WINDOW_S)
FIRST_LINE_CHECK_S = 6.0


@dataclass
class AnalysisJob:
    id: int
    t_trigger_ns: int  # press time on CLOCK_MONOTONIC
    source: str  # button | console | cli
    cameras: list[str]
    before_s: float
    after_s: float
    out_dir: str
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def window_ns(self) -> tuple[int, int]:
        """The trigger's window on the sensor clock: before_s before the press to after_s after it."""
        return self.t_trigger_ns - int(self.before_s * 1e9), self.t_trigger_ns + int(self.after_s * 1e9)


def _child_main(cfg: Config, jobs: "mp.Queue[Any]", results: "mp.Queue[Any]", nice: int, parent: int | None = None) -> None:
    from appliance.analysis.fitpool import die_with_parent

    die_with_parent(parent=parent)  # not a daemonic process (it starts the fit workers): it must not outlive us
    try:
        os.nice(nice)
    except OSError:
        pass
    from appliance.log import setup_logging

    setup_logging(cfg.logging.level, cfg.logging.modules)
    from appliance.daemon.pipeline import (NothingRecorded, check_recorded_lines, keep_window, run_job,  # heavy: in the child
                                           warm_up)
    from appliance.daemon.replay_worker import ReplayRenderer

    renderer = ReplayRenderer(results.put, logging_setup=(cfg.logging.level, cfg.logging.modules))
    renderer.start()
    resumed = renderer.resume(cfg.outputs.dir)  # the clips a stop left unwritten, below the triggers' priority
    if resumed:
        results.put({"id": -1, "stage": "clips_resumed", "ids": resumed})
    warm_up(cfg)  # the first trigger must not pay for loading the model
    _report(cfg, -1, results.put)
    next_line_check = time.monotonic() + FIRST_LINE_CHECK_S

    while True:
        try:
            wait_s = None
            if cfg.analysis.line_check_every_s > 0 and cfg.analysis.line_moved_mm > 0:
                wait_s = max(0.0, next_line_check - time.monotonic())
            item = jobs.get(timeout=wait_s)
        except queue.Empty:  # idle: is every camera's line still where its calibration puts it?
            msg = check_recorded_lines(cfg, stop=lambda: not jobs.empty())
            if msg is not None:
                results.put({"id": -1, **msg})
            next_line_check = time.monotonic() + cfg.analysis.line_check_every_s
            continue
        if item is None:
            renderer.close()
            return
        kind, payload = item
        if kind == "config":
            cfg = payload
            _report(cfg, -1, results.put)  # a lowered outputs.max_mb applies now; new calibrations are checked
            continue
        job: AnalysisJob = payload
        measured = False
        try:
            for message in run_job(job, cfg):
                if message.get("stage") == "replay_request":
                    # the clip renders on its own process; this one is free for the next trigger
                    renderer.submit(job.id, message["input"], message["path"], message["settings"])
                    continue
                measured = measured or message.get("stage") == "measured"
                results.put({"id": job.id, **message})
        except Exception as exc:
            from appliance.errors import CourtsideError

            hint = exc.hint if isinstance(exc, CourtsideError) else "see the daemon's log"
            if not isinstance(exc, CourtsideError):
                logging.getLogger("courtside.daemon.analysis").error("analysis_failed", exc_info=True)
            results.put({"id": job.id, "stage": "error", "error": str(exc), "hint": hint})
            if cfg.outputs.keep_window and not measured and not isinstance(exc, NothingRecorded):
                # a call that failed (no model, a broken calibration) is the one to measure again later
                results.put({"id": job.id, **keep_window(cfg, job, job.cameras, Path(job.out_dir), f"{job.id:06d}")})
        _report(cfg, job.id, results.put)  # after the call is out: its footage may push the oldest out
        results.put({"id": job.id, "stage": "done"})


def _report(cfg: Config, job_id: int, put: Callable[[dict[str, Any]], None]) -> None:
    """The state the daemon shows beside the calls: each camera's calibration, and the outputs
    directory kept under its limit. A failure is logged, never the job's (its call is out)."""
    from dataclasses import asdict

    from appliance.analysis.calibration import calibration_state
    from appliance.outputs.retention import prune_outputs

    put({"id": job_id, "stage": "calibrations",
         "cameras": {c.name: calibration_state(c.calibration, c.width, c.height) for c in cfg.cameras}})
    try:
        usage = prune_outputs(cfg.outputs.dir, cfg.outputs.max_mb * 1024 * 1024)
    except OSError as exc:
        log_event(log, "outputs_scan_failed", logging.WARNING, dir=cfg.outputs.dir, error=str(exc))
        return
    put({"id": job_id, "stage": "outputs", "usage": asdict(usage)})


class AnalysisWorker:
    """Runs jobs in a child process; restarts it if it dies; results arrive on `on_message`."""

    def __init__(self, cfg: Config, on_message: Callable[[dict[str, Any]], None]) -> None:
        self.cfg = cfg
        self.on_message = on_message
        self._ctx = mp.get_context("spawn")  # no fork of a process full of capture threads
        self._proc: Any = None
        self._jobs: Any = None
        self._results: Any = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self.current: AnalysisJob | None = None
        self._started_at = 0.0
        self.restarts = 0
        self.done = 0
        # False from a start until the process has warmed up (model loaded, a practice run) and
        # sent its first report: a trigger before that waits for the warm-up
        self.ready = False
        self._lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    @property
    def busy(self) -> bool:
        return self.current is not None

    def start(self) -> None:
        self.ready = False
        self._jobs = self._ctx.Queue(maxsize=4)
        self._results = self._ctx.Queue()
        env_notify = os.environ.pop("NOTIFY_SOCKET", None)  # the child must never talk to systemd
        try:
            self._proc = self._ctx.Process(
                target=_child_main, args=(self.cfg, self._jobs, self._results, self.cfg.analysis.nice, os.getpid()),
                # Not daemonic: a daemonic process may not start the refinement's worker processes.
                # stop() ends it (registered at exit too), and it dies with us (die_with_parent).
                name="courtside-analysis", daemon=False,
            )
            self._proc.start()
        finally:
            if env_notify is not None:
                os.environ["NOTIFY_SOCKET"] = env_notify
        if self._reader is None:
            self._reader = threading.Thread(target=self._read, name="analysis-results", daemon=True)
            self._reader.start()
            atexit.register(self.stop)  # before multiprocessing's exit hook joins the child
        log_event(log, "analysis_worker_started", pid=self._proc.pid, nice=self.cfg.analysis.nice)

    def submit(self, job: AnalysisJob) -> None:
        with self._lock:
            if self.current is not None:
                raise RuntimeError("the worker takes one job at a time")
            self.current = job
            self._started_at = time.monotonic()
        self._jobs.put(("job", job))

    def update_config(self, cfg: Config) -> None:
        self.cfg = cfg
        if self.alive:
            self._jobs.put(("config", cfg))

    def check(self) -> None:
        """From the supervisor loop: a dead child is restarted and its job reported failed."""
        if self._stop.is_set() or self._proc is None or self._proc.is_alive():
            return
        code = self._proc.exitcode
        log_event(log, "analysis_worker_died", logging.ERROR, exitcode=code)
        job = self.current
        self.restarts += 1
        self.start()
        self._deliver({"id": -1, "stage": "restarted"})
        if job is not None:
            self._deliver({"id": job.id, "stage": "error", "error": f"the analysis process died (exit {code})",
                           "hint": "the next trigger is served by a fresh process; see the log"})
            self._deliver({"id": job.id, "stage": "done"})

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._results.get(timeout=0.2)
            except queue.Empty:
                continue
            except (EOFError, OSError):
                time.sleep(0.2)
                continue
            self._deliver(msg)

    def _deliver(self, msg: dict[str, Any]) -> None:
        if msg.get("id") == -1 and msg.get("stage") == "calibrations":  # the first report follows warm_up
            self.ready = True
        if msg.get("stage") == "done":
            with self._lock:
                if self.current is not None and self.current.id == msg.get("id"):
                    self.current = None
                    self.done += 1
        try:
            self.on_message(msg)
        except Exception:
            log.error("analysis_message_handler_failed", exc_info=True)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._proc is not None:
            try:
                self._jobs.put_nowait(None)
            except Exception:
                pass
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(2.0)
        if self._reader is not None:
            self._reader.join(1.0)
