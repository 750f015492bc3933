"""The appliance daemon's supervisor: starts every part, keeps them running, serves triggers.

Parts: one CaptureService (+ its Recorder) per camera, the button bridge, the operator console,
the analysis worker process, and the status socket. The main thread runs a 4 Hz loop that
dispatches queued triggers, restarts dead parts, updates systemd's STATUS= and sends WATCHDOG=1 —
only while every part is alive and making progress.

Health for the watchdog means "supervised and working", not "every camera present": an unplugged
camera is being reopened by a live thread (degraded, shown in STATUS), while a hung thread makes
the daemon unhealthy so systemd restarts it.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import logging
import os
import shlex
import signal
import statistics
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from appliance.config import CameraConfig, Config, load_config
from appliance.daemon.analysis_worker import AnalysisJob, AnalysisWorker
from appliance.daemon.commands import measure_command
from appliance.daemon.notify import Notifier
from appliance.daemon.sinks import RecorderBank
from appliance.daemon.status_socket import StatusServer
from appliance.daemon.watchdog import CaptureService, Opener, default_opener
from appliance.errors import ConfigError, CourtsideError, UsageError
from appliance.log import log_event
from appliance.outputs.calls import find_call, verdict_line
from appliance.outputs.events import EventLog, read_events
from appliance.outputs.retention import disks_of
from appliance.recording.index import current_boot_id
from drivers.base import monotonic_ns

log = logging.getLogger("courtside.daemon")

LED_FOR_VERDICT = {"IN": "in", "OUT": "out", "TOO_CLOSE_TO_CALL": "too_close"}
TICK_S = 0.25  # the supervisor loop's beat
READY_GRACE_S = 60.0  # READY=1 anyway after this, degraded, so one dead camera cannot block the rest


MAX_RECOVERIES = 2  # starts that may try a trigger an earlier run journalled and did not measure


@dataclass
class TriggerRecord:
    id: int
    t_ns: int
    source: str
    state: str = "queued"  # queued | analysing | done | cancelled | failed
    t_received_ns: int = 0
    result: dict[str, Any] | None = None
    error: str | None = None
    event_written: bool = False
    recovered: bool = False  # journalled by an earlier run of the daemon that did not measure it


class _RecentLog(logging.Handler):
    """Warnings and errors kept for the console's `log` command."""

    def __init__(self, n: int = 200) -> None:
        super().__init__(logging.WARNING)
        self.lines: collections.deque[str] = collections.deque(maxlen=n)

    def emit(self, record: logging.LogRecord) -> None:
        ts = time.strftime("%H:%M:%S", time.localtime(record.created))
        fields = " ".join(f"{k}={v}" for k, v in record.__dict__.items()
                          if k in ("camera", "error", "reason", "path", "id"))
        self.lines.append(f"{ts} {record.levelname.lower()} {record.getMessage()} {fields}".rstrip())


def unclosed_triggers(events: Iterable[dict[str, Any]]) -> tuple[int, tuple[dict[int, dict[str, Any]], collections.Counter[int]]]:
    """From an events.jsonl's lines: the highest call number, and the triggers journalled with no
    verdict that closes them (a NOT_MEASURED of a stop does not: the next start measures it) with
    how many starts tried each already ("recovery" lines)."""
    last_id = 0
    journal: dict[int, dict[str, Any]] = {}
    closed: set[int] = set()
    tries: collections.Counter[int] = collections.Counter()
    for ev in events:
        i = ev.get("id")
        if not isinstance(i, int):
            continue
        last_id = max(last_id, i)
        kind = ev.get("kind")
        if kind == "trigger" and i not in closed:
            journal[i] = ev
        elif kind == "recovery":
            tries[i] += 1
        elif kind == "verdict" and not (ev.get("verdict") == "NOT_MEASURED" and ev.get("reason") == "daemon_stopped"):
            closed.add(i)
            journal.pop(i, None)
    return last_id, (journal, collections.Counter({i: n for i, n in tries.items() if i in journal}))


class Supervisor:
    def __init__(self, cfg: Config, *, opener: Opener | None = None, notifier: Notifier | None = None,
                 bridge_factory: Callable[..., Any] | None = None,
                 console_factory: Callable[..., Any] | None = None) -> None:
        self.cfg = cfg
        self.opener: Opener = opener or self._default_opener
        self.notifier = notifier or Notifier()
        self._bridge_factory = bridge_factory
        self._console_factory = console_factory
        self.events = EventLog(cfg.outputs.dir)
        self._boot_id = current_boot_id().hex()  # the journal's triggers of this boot are measurable
        self.recorders = RecorderBank(cfg.recording)
        self.captures: dict[str, CaptureService] = {}
        self.worker = AnalysisWorker(cfg, self._on_analysis)
        self.socket = StatusServer(cfg.daemon.socket)
        self.bridge: Any = None
        self.console: Any = None
        self.armed = True
        self._lock = threading.RLock()
        # events.jsonl read once: the ids go on after its last, and start() recovers its unmeasured
        # triggers from this same reading (a trigger that comes in meanwhile is live, not recovered).
        # Line by line, keeping only what that needs: a season's file is ~25 MB, ~160 MB as a list.
        last_id, self._unclosed = unclosed_triggers(read_events(self.events.path))
        self._next_id = last_id + 1
        self.triggers: dict[int, TriggerRecord] = {}
        self.pending: collections.deque[int] = collections.deque()
        self.finished: list[int] = []
        self._stop = threading.Event()
        self._reload = threading.Event()
        self._wake = threading.Event()
        self._ready_sent = False
        self._healthy = False  # as the last tick found it
        self._started_mono = time.monotonic()
        self.recent = _RecentLog()
        self.rejected_triggers = 0
        self._clips_pending: set[int] = set()  # verdicts out whose replay clip is still being rendered
        self._outputs: dict[str, Any] | None = None  # the outputs directory's size, as the analysis process last saw it
        self._pruned_calls = 0  # calls whose files it pruned since this start (outputs.max_mb)
        self._calibrations: dict[str, dict[str, Any]] = {}  # each camera's, as the analysis process last checked it
        self._lines: dict[str, dict[str, Any]] = {}  # each camera's last line check (pipeline.check_lines), with its call's id
        self._moved: dict[str, float] = {}  # cameras whose line lies off its calibrated place (analysis.line_moved_mm): mm
        self._dropped: dict[str, int] = {}
        # the longest wait between two frames read since start, and when it ended (uptime s, to a tick)
        self._worst_gap: dict[str, tuple[float, float]] = {}
        self._not_recording: dict[str, tuple[float, int]] = {}  # camera -> (since, frames lost before): disk full
        self._camera_down: dict[str, float] = {}  # camera -> since when it has not streamed (after it once did)
        self.listeners: list[Callable[[str, dict[str, Any]], None]] = []  # (kind, payload) for tests/console

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        logging.getLogger().addHandler(self.recent)
        Path(self.cfg.outputs.dir).mkdir(parents=True, exist_ok=True)
        self._check_recordings_dir()
        for warning in disks_of(self.cfg):
            log_event(log, "disk_too_small", logging.WARNING, problem=warning)
        self._register_commands()  # before the socket listens: a client that connects at once gets answers
        self.socket.start()  # refuses a second daemon on the same socket: only then is the journal ours
        self._recover_triggers()
        self.worker.start()
        services = [self._make_capture(cam) for cam in self.cfg.cameras]
        for svc in services:  # every camera is made before the first one streams
            svc.start()
        self._start_bridge()
        self._start_console()
        self.notifier.status(f"starting: {len(self.captures)} cameras")
        log_event(log, "daemon_started", cameras=len(self.captures), pid=os.getpid(), config=self.cfg.source)

    def _check_recordings_dir(self) -> None:
        d = Path(self.cfg.recording.dir)
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"recording.dir {d} cannot be created: {exc.strerror}",
                              hint="create it and give the courtside user write access",
                              problems=[f"recording.dir: {d}: {exc.strerror}"]) from None
        if not os.access(d, os.W_OK):
            raise ConfigError(f"recording.dir {d} is not writable", hint="chown it to the courtside user",
                              problems=[f"recording.dir: {d}: not writable"])

    def _default_opener(self, cam: CameraConfig) -> Any:
        """The product's camera for `cam`. Aravis frames view the camera's pooled buffers while the
        recorder's queue holds them, so the pool is sized beyond that camera's queue."""
        return default_opener(cam, frames_held=self.recorders.queue_capacity(cam.name))

    def _make_capture(self, cam: CameraConfig) -> CaptureService:
        recorder = self.recorders.add_camera(cam)  # before the camera streams: see sinks.py
        svc = CaptureService(cam, recorder, no_frames_s=self.cfg.daemon.watchdog_no_frames_s,
                             backoff_max_s=self.cfg.daemon.reopen_backoff_max_s, opener=self.opener)
        svc.prepare()
        self.captures[cam.name] = svc
        return svc

    def _start_capture(self, cam: CameraConfig) -> None:
        self._make_capture(cam).start()

    def _start_bridge(self) -> None:
        port = self.cfg.trigger.port
        if not port:
            return
        factory = self._bridge_factory or _default_bridge_factory
        try:
            self.bridge = factory(self.cfg.trigger, self._on_button_trigger, self._on_button_cancel)
            self.bridge.start()
        except CourtsideError as exc:
            log_event(log, "button_box_unavailable", logging.WARNING, port=port, error=str(exc))
        except ImportError:
            log_event(log, "button_bridge_not_installed", logging.WARNING)
            self.bridge = None

    def _start_console(self) -> None:
        port = self.cfg.console.port
        if not port:
            return
        factory = self._console_factory or _default_console_factory
        try:
            from appliance.daemon.backend import SupervisorBackend

            self.console = factory(self.cfg.console, SupervisorBackend(self))
            self.console.start()
        except CourtsideError as exc:
            log_event(log, "console_unavailable", logging.WARNING, port=port, error=str(exc))
        except ImportError:
            log_event(log, "console_not_installed", logging.WARNING)
            self.console = None

    def run(self) -> int:
        """Main loop in the main thread until SIGTERM/SIGINT; returns the exit code."""
        self._install_signals()
        try:
            self.start()  # a part that cannot start (recordings dir, a busy camera) still gets shut down
            while not self._stop.is_set():
                self._tick()
                self._wake.wait(self._sleep_s())
                self._wake.clear()
        finally:
            self.shutdown()
        return 0

    def _sleep_s(self) -> float:
        """Until the next tick: TICK_S, or sooner when the watchdog's ping falls due before it
        (a tick on a fixed 0.25 s beat sent pings up to a quarter second late, 0.5-0.75 s apart,
        which left a stall of the loop little room under WatchdogSec)."""
        due = self.notifier.watchdog_wait_s()
        if due is None or not self._healthy:  # an unhealthy daemon sends no ping to wake for
            return TICK_S
        return min(TICK_S, due + 0.005)

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        signal.signal(signal.SIGTERM, lambda *_: self.request_stop())
        signal.signal(signal.SIGINT, lambda *_: self.request_stop())
        signal.signal(signal.SIGHUP, lambda *_: self.request_reload())

    def request_stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def request_reload(self) -> None:
        self._reload.set()
        self._wake.set()

    def shutdown(self) -> None:
        self.notifier.stopping()
        log_event(log, "daemon_stopping")
        for part in (self.bridge, self.console):
            if part is not None:
                try:
                    part.stop()
                except Exception:
                    log.error("part_stop_failed", exc_info=True)
        for svc in self.captures.values():
            svc.stop()
        self.recorders.close()  # flushes encoders, closes segments and indexes
        self.worker.stop()
        self._record_unfinished()
        self.socket.stop()
        logging.getLogger().removeHandler(self.recent)
        log_event(log, "daemon_stopped")

    def _journal(self, rec: TriggerRecord) -> None:
        """The trigger, durable before it is measured: a daemon that dies (or stops) before its
        verdict leaves it in events.jsonl, and the next start measures it (_recover_triggers)."""
        # if it cannot be written the call goes on; only a crash before its verdict would lose it
        self._append_event({"kind": "trigger", "id": rec.id, "source": rec.source, "t_trigger_ns": rec.t_ns,
                            "t_received_ns": rec.t_received_ns, "wall_time": time.time(), "boot_id": self._boot_id})

    def _append_event(self, event: dict[str, Any]) -> bool:
        """One line into events.jsonl; one that cannot be written is logged, and False."""
        try:
            self.events.append(event)
        except CourtsideError as exc:
            log_event(log, "event_not_written", logging.ERROR, trigger=event.get("id"), error=str(exc))
            return False
        return True

    def _not_measured(self, rec: TriggerRecord, reason: str, why: str, window: dict[str, Any] | None = None) -> None:
        """A trigger's NOT_MEASURED line, with the commands that measure it by hand."""
        window = window or self._window_by_hand(rec)
        log_event(log, "trigger_not_measured", logging.WARNING, id=rec.id, reason=reason, until=window["until"])
        self._write_event(rec, {"kind": "verdict", "verdict": "NOT_MEASURED", "reason": reason, "window": window,
                                "hint": f"{why}; by hand: " + window["commands"]})

    def _recover_triggers(self) -> None:
        """Triggers journalled by an earlier run and never measured (a crash, a kill, a stop
        before their turn) are measured now, in order, when their window was recorded on this
        boot's clock; those of an earlier boot get NOT_MEASURED with the commands that measure
        them by wall-clock time."""
        journal, tries = self._unclosed
        self._unclosed = ({}, collections.Counter())
        for tid in sorted(journal):
            ev = journal[tid]
            rec = TriggerRecord(tid, int(ev["t_trigger_ns"]), str(ev.get("source", "?")),
                                t_received_ns=int(ev.get("t_received_ns", ev["t_trigger_ns"])), recovered=True)
            with self._lock:
                self.triggers[tid] = rec
            if ev.get("boot_id") == self._boot_id and tries[tid] < MAX_RECOVERIES:
                # counted, so that a trigger whose measurement brings the daemon down is tried only so often
                if self._append_event({"kind": "recovery", "id": tid, "attempt": tries[tid] + 1}):
                    with self._lock:
                        self.pending.append(tid)
                    log_event(log, "trigger_recovered", id=tid, source=rec.source, t_ns=rec.t_ns, attempt=tries[tid] + 1)
            elif ev.get("boot_id") == self._boot_id:
                self._not_measured(rec, "recovery_failed", f"{MAX_RECOVERIES} restarts did not measure it (see the log)")
            else:  # another boot: this clock's t_ns cannot find it; the wall clock can
                press_wall_s = float(ev.get("wall_time", 0.0)) - (rec.t_received_ns - rec.t_ns) / 1e9
                self._not_measured(rec, "recorded_before_reboot", "the daemon restarted after a reboot",
                                   self._window_by_hand(rec, press_wall_s=press_wall_s))

    def _record_unfinished(self) -> None:
        """At a stop, the triggers not measured and the clips not written go into events.jsonl,
        each with the commands that make it by hand: the recording holds every window (its
        segments were closed above), so a stop loses no call, it only postpones it."""
        with self._lock:
            unmeasured = [r for r in self.triggers.values() if r.state in ("queued", "analysing") and not r.event_written]
            clips = sorted(self._clips_pending)
            self._clips_pending.clear()
        for rec in sorted(unmeasured, key=lambda r: r.id):
            self._not_measured(rec, "daemon_stopped", "the daemon stopped before measuring it; it measures it when it "
                               "starts again on this boot")
        for job_id in clips:
            log_event(log, "replay_failed", logging.WARNING, id=job_id, error="daemon_stopped")
            rec = self.triggers.get(job_id)  # None: a clip of an earlier run's call, resumed by this one
            by_hand = self._window_by_hand(rec)["commands"] if rec is not None else "see its trigger's replay_failed line"
            self._append_event({"kind": "replay_failed", "id": job_id, "error": "the daemon stopped before the clip was written",
                                "hint": "the next start renders it; or by hand: " + by_hand})

    def _window_by_hand(self, rec: TriggerRecord, press_wall_s: float | None = None) -> dict[str, Any]:
        """The trigger's window as `courtside clip` takes it (wall clock: it also finds the
        recording after a reboot), and the commands that cut and measure it. `press_wall_s`: the
        press on the wall clock, for a trigger of another boot (default: from this boot's clock)."""
        after_s, before_s = self.cfg.trigger.after_s, self.cfg.trigger.before_s
        if press_wall_s is None:
            press_wall_s = time.time() - (monotonic_ns() - rec.t_ns) / 1e9
        end_wall_s = press_wall_s + after_s
        until = datetime.datetime.fromtimestamp(end_wall_s).astimezone().isoformat(timespec="milliseconds")
        last = f"{before_s + after_s:g}s"
        out = Path(self.cfg.outputs.dir)
        steps, measured = [], []
        for cam in self.cfg.cameras:
            clip = out / f"trigger_{rec.id:06d}_{cam.name}.ts"
            steps.append(f"courtside clip {cam.name} --until {until} --last {last} --out {shlex.quote(str(clip))}")
            if cam.calibration:
                measured.append((clip, cam.calibration))
        if measured:  # the calibrated cameras' clips measured together, as the daemon calls them
            stem = measured[0][0] if len(measured) == 1 else out / f"trigger_{rec.id:06d}.ts"
            steps.append(measure_command(self.cfg, [str(c) for c, _ in measured], [cal for _, cal in measured], rec.t_ns,
                                         report=str(stem.with_suffix(".png")), replay=str(stem.with_suffix(".mp4"))))
        return {"until": until, "last_s": before_s + after_s, "cameras": [c.name for c in self.cfg.cameras],
                "commands": "; ".join(steps)}

    # ------------------------------------------------------------------ the loop
    def _tick(self) -> None:
        if self._reload.is_set():
            self._reload.clear()
            self.reload()
        self.worker.check()
        self._dispatch()
        self._note_drops()
        self._note_cameras()
        self._note_recording()
        healthy, summary = self.health()
        self._healthy = healthy
        if not self._ready_sent:
            streaming = all(s.ever_streamed.is_set() for s in self.captures.values())
            if streaming or time.monotonic() - self._started_mono > READY_GRACE_S:
                self.notifier.ready(summary)
                self._ready_sent = True
                log_event(log, "daemon_ready", status=summary)
        else:
            self.notifier.status(summary)
        if healthy and self.notifier.watchdog_due():
            self.notifier.watchdog()

    def _note_drops(self) -> None:
        """A camera that lost frames says so in the log (and the console's `log`), once per tick."""
        for name, svc in self.captures.items():
            st = svc.status()
            gap_ms = svc.take_longest_read_gap_ms()  # over this tick, asked every tick
            if gap_ms is not None and (name not in self._worst_gap or gap_ms > self._worst_gap[name][0]):
                self._worst_gap[name] = (gap_ms, time.monotonic() - self._started_mono)
            before = self._dropped.get(name, 0)
            if st.frames_dropped > before:
                # the longest wait between two frames read: beyond what the camera's buffers hold,
                # the capture thread fell behind (the CPU, the GIL); below it, the camera skipped
                log_event(log, "camera_dropped_frames", logging.WARNING, camera=name,
                          dropped=st.frames_dropped - before, total=st.frames_dropped,
                          longest_read_gap_ms=None if gap_ms is None else round(gap_ms, 1))
            self._dropped[name] = st.frames_dropped

    def _note_cameras(self) -> None:
        """A camera that stops streaming, and streams again, is announced on the console: the
        operator learns it when it happens, not from the next call."""
        for name in [n for n in self._camera_down if n not in self.captures]:
            del self._camera_down[name]  # removed by a reload
        for name, svc in list(self.captures.items()):
            if not svc.ever_streamed.is_set():
                continue  # still starting: READY and STATUS tell that
            ok = svc.healthy
            if not ok and name not in self._camera_down:
                self._camera_down[name] = time.monotonic()
                why = svc.status().last_error or f"no frames for {self.cfg.daemon.watchdog_no_frames_s:g} s"
                self._announce(f"camera {name}: lost ({why}); reconnecting")
            elif ok and name in self._camera_down:
                down_s = time.monotonic() - self._camera_down.pop(name)
                self._announce(f"camera {name}: streaming again after {down_s:.0f} s, recording into a new segment")

    def _note_recording(self) -> None:
        """A recorder paused by a full disk (the ring had nothing left it may prune) is announced
        on the console when it pauses and when it records again: the operator must not learn it
        from a call that finds no footage."""
        for name in [n for n in self._not_recording if n not in self.captures]:
            del self._not_recording[name]  # a camera a reload removed records nothing, full disk or not
        for name in list(self.captures):
            st = self.recorders.stats(name)
            if st is None:
                continue
            lost = int(st.get("dropped_disk_full") or 0)
            if st.get("disk_full") and name not in self._not_recording:
                self._not_recording[name] = (time.monotonic(), lost)
                free_gb = (st.get("disk_free_bytes") or 0) / 1e9
                self._announce(f"camera {name}: NOT RECORDING, the disk is full ({free_gb:.1f} GB free under "
                               f"{self.cfg.recording.dir}); free space there (old events, other files) or lower "
                               "recording.max_bytes; it records again by itself")
            elif not st.get("disk_full") and name in self._not_recording:
                since, before = self._not_recording.pop(name)
                self._announce(f"camera {name}: recording again after {time.monotonic() - since:.0f} s "
                               f"({lost - before} frames lost meanwhile)")

    def health(self) -> tuple[bool, str]:
        """(every part alive and progressing, one-line STATUS text)."""
        problems: list[str] = []
        streaming = 0
        for name, svc in self.captures.items():
            if not svc.alive:
                problems.append(f"{name} capture thread dead")
            elif svc.healthy:
                streaming += 1
            if not self.recorders.healthy(name):
                problems.append(f"{name} recorder dead")
        if not self.worker.alive:
            problems.append("analysis process down")
        degraded = [n for n, s in self.captures.items() if not s.healthy]
        text = f"{streaming}/{len(self.captures)} cameras streaming"
        if degraded:
            text += " (reconnecting: " + ", ".join(degraded) + ")"
        text += f"; queue {len(self.pending)}"
        moved = sorted(n for n in self._moved if n in self.captures)
        if moved:
            text = "CAMERA MOVED? (" + ", ".join(f"{n}: line {self._moved[n]:+.0f} mm off" for n in moved) + "); " + text
        unusable = sorted(n for n, st in self._calibrations.items() if st.get("state") == "unusable" and n in self.captures)
        if unusable:  # no fault for the watchdog either: a restart mends no calibration file
            text = f"CANNOT MEASURE ({', '.join(unusable)}: calibration unusable); " + text
        if self._not_recording:
            # not a fault for the watchdog: a restart frees no disk, and the recorders resume by themselves
            text = f"NOT RECORDING ({', '.join(sorted(self._not_recording))}: disk full); " + text
        last = self.last_verdict()
        if last:
            text += f"; last #{last['id']} {last.get('verdict')}"
        if problems:
            text = "UNHEALTHY: " + "; ".join(problems) + "; " + text
        return (not problems, text)

    # ------------------------------------------------------------------ triggers
    def _on_button_trigger(self, ev: Any) -> None:
        t_ns = int(getattr(ev, "t_host_ns", 0) or monotonic_ns())
        try:
            self.trigger("button", t_ns, meta={"box_seq": getattr(ev, "seq", None)})
        except CourtsideError as exc:
            log_event(log, "trigger_rejected", logging.WARNING, source="button", error=str(exc))

    def _on_button_cancel(self, ev: Any = None) -> None:
        try:
            self.cancel_last("button")
        except CourtsideError as exc:
            log_event(log, "cancel_rejected", logging.WARNING, source="button", error=str(exc))

    def trigger(self, source: str, t_ns: int | None = None, meta: dict[str, Any] | None = None) -> dict[str, Any]:
        """Queue a measurement of the moment `t_ns` (default: now). Never blocks."""
        now = monotonic_ns()
        if not self.armed:
            self.rejected_triggers += 1
            raise UsageError("the appliance is disarmed", hint="type `arm` on the console first")
        with self._lock:
            if len(self.pending) >= self.cfg.analysis.max_queue:
                self.rejected_triggers += 1
                raise UsageError(f"{len(self.pending)} triggers are already waiting",
                                 hint="wait for the queue to drain (see status)")
            rec = TriggerRecord(self._next_id, int(t_ns or now), source, t_received_ns=now)
            self._next_id += 1
            self.triggers[rec.id] = rec
            self.pending.append(rec.id)
            position = len(self.pending) + (1 if self.worker.busy else 0)
        log_event(log, "trigger", id=rec.id, source=source, t_ns=rec.t_ns, queue=len(self.pending),
                  **(meta or {}))
        self._journal(rec)
        self._led("measuring")
        self._emit("trigger", {"id": rec.id, "source": source, "position": position})
        self._wake.set()
        return {"id": rec.id, "t_ns": rec.t_ns, "position": position}

    def cancel_last(self, source: str) -> dict[str, Any]:
        """Long press: the latest trigger that is not already cancelled is withdrawn."""
        with self._lock:
            live = [r for r in self.triggers.values() if r.state != "cancelled"]
            if not live:
                raise UsageError("nothing to cancel", hint="no trigger was received yet")
            rec = max(live, key=lambda r: r.id)
            previous = rec.state
            rec.state = "cancelled"
            if rec.id in self.pending:
                self.pending.remove(rec.id)
        if previous in ("done", "failed"):
            # Already published: the event log records the withdrawal, never rewrites history.
            self.events.append({"kind": "cancel", "id": rec.id, "source": source, "t_ns": monotonic_ns()})
        elif previous == "queued":
            self._write_event(rec, {"kind": "verdict", "verdict": "CANCELLED"})
        log_event(log, "trigger_cancelled", id=rec.id, source=source, was=previous)
        self._announce(f"#{rec.id} cancelled")
        self._led("idle")
        self._emit("cancel", {"id": rec.id, "was": previous})
        return {"id": rec.id, "was": previous}

    def _dispatch(self) -> None:
        with self._lock:
            if self.worker.busy or not self.pending or not self.worker.alive:
                return
            rec = self.triggers[self.pending.popleft()]
            rec.state = "analysing"
        cams = [c.name for c in self.cfg.cameras if c.name in self.captures]
        job = AnalysisJob(rec.id, rec.t_ns, rec.source, cams, self.cfg.trigger.before_s, self.cfg.trigger.after_s,
                          self.cfg.outputs.dir)
        self.worker.submit(job)
        log_event(log, "analysis_started", id=rec.id, pid=self.worker.pid)

    def _on_analysis(self, msg: dict[str, Any]) -> None:
        """Runs on the worker's reader thread."""
        stage = msg.get("stage")
        if stage == "restarted":  # a fresh analysis process: the clips the old one had in hand are lost
            self._clips_pending.clear()
            return
        if stage == "clips_resumed":  # ... unless it left their jobs on disk: it renders them now
            with self._lock:
                self._clips_pending.update(int(i) for i in msg.get("ids") or [])
            return
        if stage == "outputs":
            self._on_outputs(msg["usage"])
            return
        if stage == "calibrations":
            self._on_calibrations(msg.get("cameras") or {})
            return
        rec = self.triggers.get(int(msg.get("id", -1)))
        if stage in ("replay", "replay_failed"):
            self._on_clip(int(msg["id"]), rec, msg)
            return
        if stage == "line_check":  # the line where the calibration puts it? (pipeline.check_lines; id -1: between calls)
            self._on_line_check(int(msg["id"]) if int(msg.get("id", -1)) > 0 else None, msg)
            return
        if stage == "window":  # the call's footage kept beside its report (pipeline.keep_window)
            body = {k: v for k, v in msg.items() if k not in ("id", "stage")}
            self._append_event({"kind": "window", "id": int(msg["id"]), **body})
            self._emit("window", {"id": int(msg["id"]), **body})
            return
        if rec is None:
            return
        if stage == "measured":
            result = msg["result"]
            rec.result = result
            if result.get("replay"):
                self._clips_pending.add(rec.id)
            if rec.state == "cancelled":
                self._write_event(rec, {"kind": "verdict", **result, "cancelled": True})
                return
            rec.state = "done"
            if not rec.recovered:  # what the operator waited, from the press (the sensor clock is CLOCK_MONOTONIC)
                result["press_to_verdict_s"] = round((monotonic_ns() - rec.t_ns) * 1e-9, 2)
            self._write_event(rec, {"kind": "verdict", **result})  # durable before it is announced
            # a call the events log could not take is still called, and the operator is told
            unsaved = "" if rec.event_written else f" (NOT SAVED: {self.events.path} could not be written; see the log)"
            self._announce(verdict_line(rec.id, result) + (" (pressed before the daemon restarted)" if rec.recovered else "")
                           + unsaved)
            if not rec.recovered:  # the box's lights answer the press just made, not one from before a restart
                self._led(LED_FOR_VERDICT.get(str(result.get("verdict")), "idle"))
            self._emit("verdict", {"id": rec.id, **result})
        elif stage == "error":
            rec.error = str(msg.get("error"))
            if rec.state != "cancelled":
                rec.state = "failed"
            self._write_event(rec, {"kind": "verdict", "verdict": "ERROR", "reason": rec.error,
                                    "hint": msg.get("hint")})
            self._announce(f"#{rec.id} not measured: {rec.error}")
            self._led("fault")
            self._emit("error", {"id": rec.id, "error": rec.error})
        elif stage == "done":
            self._wake.set()

    def _on_outputs(self, usage: dict[str, Any]) -> None:
        """The outputs directory measured (and pruned to outputs.max_mb) by the analysis process:
        what it deleted gets its own line in events.jsonl, so a call's missing files are explained."""
        removed = list(usage.get("removed") or [])
        with self._lock:
            self._outputs = {k: usage.get(k) for k in ("dir", "bytes", "max_bytes", "calls")}
            self._pruned_calls += len(usage.get("pruned_calls") or [])
        if removed:
            body = {"calls": usage.get("pruned_calls"), "files": [Path(f).name for f in removed],
                    "freed_bytes": usage.get("freed_bytes"), "bytes": usage.get("bytes"),
                    "max_bytes": usage.get("max_bytes"), "wall_time": time.time()}
            self._append_event({"kind": "pruned", **body})
            self._emit("pruned", body)

    def _on_calibrations(self, cameras: dict[str, dict[str, Any]]) -> None:
        """Each camera's calibration as checked by the analysis process: one that cannot measure
        its frames (missing, corrupt, another image size) is announced when it is found, not at
        the first press, and again when it is usable."""
        with self._lock:
            before, self._calibrations = self._calibrations, dict(cameras)
        for name, st in cameras.items():
            was = (before.get(name) or {}).get("state")
            if st.get("state") == "unusable" and (was != "unusable" or before[name].get("error") != st.get("error")):
                log_event(log, "calibration_unusable", logging.WARNING, camera=name, path=st.get("path"),
                          error=st.get("error"))
                self._announce(f"camera {name}: CALLS CANNOT BE MEASURED: {st.get('error')} ({st.get('hint')})")
            elif st.get("state") == "ok" and was == "unusable":
                self._announce(f"camera {name}: calibration usable again ({st.get('path')})")

    def _on_line_check(self, call_id: int | None, msg: dict[str, Any]) -> None:
        """Each camera's line as seen in a call's window (or, `call_id` None, in the live recording
        between calls) against its calibration: kept in events.jsonl beside the call (the
        calibration held, or did not, when it was made); a camera whose line lies off by more than
        the limit is announced as moved, and when it is back."""
        limit = float(msg.get("limit_mm") or 0.0)
        cams = msg.get("cameras") or {}
        wall = float(msg["wall_time"]) if msg.get("wall_time") is not None else time.time()
        where = f"#{call_id}" if call_id is not None else datetime.datetime.fromtimestamp(wall).strftime("%H:%M:%S")
        seen = f"in {where}" if call_id is not None else f"at {where}"  # a call's window, or the live recording
        self._append_event({"kind": "line_check", **({"id": call_id} if call_id is not None else {}), "wall_time": wall,
                            "cameras": cams, "limit_mm": limit, "ms": msg.get("ms")})
        for name, check in cams.items():
            off = check.get("offset_mm")
            with self._lock:
                self._lines[name] = {**check, "id": call_id, "seen": where}
            if off is None:
                continue  # too few edges seen (the line hidden, the picture too dark): no news either way
            if abs(off) > limit:
                first = name not in self._moved
                self._moved[name] = off
                if not first:
                    continue
                log_event(log, "camera_moved", logging.WARNING, camera=name, offset_mm=off, id=call_id)
                self._announce(f"camera {name}: the line lies {off:+.0f} mm from where its calibration puts it (seen "
                               f"{seen}): the camera may have moved, and its calls with it; check it with courtside "
                               "calibrate check and calibrate it again")
            elif name in self._moved:
                del self._moved[name]
                self._announce(f"camera {name}: the line is back where its calibration puts it ({off:+.1f} mm {seen})")
        self._emit("line_check", {"id": call_id, "cameras": cams, "limit_mm": limit})

    def _on_clip(self, job_id: int, rec: TriggerRecord | None, msg: dict[str, Any]) -> None:
        """A replay clip written or failed (the verdict stands either way). `rec` None: a clip of
        an earlier run's call that this run's analysis process resumed (replay_worker.resume)."""
        stage = str(msg.get("stage"))
        self._clips_pending.discard(job_id)
        if stage == "replay":
            body = {"path": msg.get("path"), "render_ms": msg.get("render_ms"), "frames": msg.get("frames")}
        else:
            log_event(log, "replay_failed", logging.WARNING, id=job_id, error=msg.get("error"), hint=msg.get("hint"))
            body = {"error": msg.get("error"), "hint": msg.get("hint")}
            if rec is not None:
                body["remake"] = self._window_by_hand(rec)["commands"]
            self._announce(f"#{job_id} replay clip not made: {msg.get('error')} (the call stands; events.jsonl says "
                           "how to make it)")
        if rec is None:
            body["resumed"] = True
        self._append_event({"kind": stage, "id": job_id, **body})
        self._emit(stage, {"id": job_id, **body})

    def _write_event(self, rec: TriggerRecord, body: dict[str, Any]) -> None:
        if rec.event_written and body.get("kind") == "verdict":
            return
        event = {"id": rec.id, "source": rec.source, "t_trigger_ns": rec.t_ns,
                 "t_received_ns": rec.t_received_ns, "wall_time": time.time(), **body}
        if rec.recovered:
            event["recovered"] = True  # measured by a later run of the daemon than the one that got it
        if self._append_event(event):
            rec.event_written = True

    def _announce(self, line: str) -> None:
        log_event(log, "announce", text=line)
        console = self.console
        if console is not None:
            try:
                console.write(("\r\n" + line + "\r\n").encode())
            except Exception:  # a console cable that is out must not stop the verdict
                log.warning("console_announce_failed", exc_info=True)

    def _led(self, pattern: str) -> None:
        bridge = self.bridge
        if bridge is None:
            return
        try:
            bridge.set_led(pattern)
        except Exception as exc:  # a box that is gone gets its LED when it returns
            log_event(log, "led_failed", logging.DEBUG, pattern=pattern, error=str(exc))

    def _emit(self, kind: str, payload: dict[str, Any]) -> None:
        for fn in list(self.listeners):
            try:
                fn(kind, payload)
            except Exception:
                log.warning("listener_failed", exc_info=True)

    # ------------------------------------------------------------------ queries and controls
    def _latencies(self) -> dict[str, Any] | None:
        """This run's press -> verdict times: what the box makes its operator wait (None: no call yet)."""
        got = sorted(float(r.result["press_to_verdict_s"]) for r in self.triggers.values()
                     if r.result and r.result.get("press_to_verdict_s") is not None)
        if not got:
            return None
        return {"calls": len(got), "median": round(statistics.median(got), 2), "max": got[-1]}

    def last_verdict(self) -> dict[str, Any] | None:
        done = [r for r in self.triggers.values() if r.state == "done" and r.result]
        if not done:
            return None
        r = max(done, key=lambda r: r.id)
        return {"id": r.id, **(r.result or {})}

    def verdict(self, n: int) -> dict[str, Any] | None:
        r = self.triggers.get(n)
        if r is None:  # an earlier run's: its last verdict line (a recovered trigger's supersedes its NOT_MEASURED)
            call = find_call(self.events.path, n)
            return call.verdict if call is not None else None
        return {"id": r.id, "state": r.state, "error": r.error, **(r.result or {})}

    def set_control(self, camera: str, name: str, value: float) -> float:
        svc = self.captures.get(camera)
        if svc is None:
            raise UsageError(f"no camera named {camera!r}", hint="cameras: " + ", ".join(self.captures))
        return svc.set_control(name, value)

    def status(self) -> dict[str, Any]:
        healthy, summary = self.health()
        cams = []
        for name, svc in self.captures.items():
            st = dataclasses.asdict(svc.status())
            st["recorder"] = self.recorders.stats(name)
            st["calibration"] = self._calibrations.get(name)
            st["line_check"] = self._lines.get(name)
            gap_ms, at_s = self._worst_gap.get(name, (None, None))
            st["longest_read_gap_ms"] = None if gap_ms is None else round(gap_ms, 1)
            st["longest_read_gap_at_s"] = None if at_s is None else round(at_s, 1)  # uptime: beside the triggers' times
            cams.append(st)
        bridge = None
        if self.bridge is not None:
            try:
                bs = self.bridge.status()
                bridge = dataclasses.asdict(bs) if dataclasses.is_dataclass(bs) else bs
            except Exception as exc:
                bridge = {"state": "error", "error": str(exc)}
        with self._lock:
            queue_ids = list(self.pending)
        return {
            "healthy": healthy, "summary": summary, "pid": os.getpid(), "armed": self.armed,
            "uptime_s": round(time.monotonic() - self._started_mono, 1), "config": self.cfg.source,
            "cameras": cams,
            "button_box": bridge if self.cfg.trigger.port else {"state": "not configured"},
            "console": {"port": self.cfg.console.port or None, "running": self.console is not None,
                        **({"tty": self.console.tty_path} if hasattr(self.console, "tty_path") else {})},
            "analysis": {"pid": self.worker.pid, "alive": self.worker.alive, "ready": self.worker.ready,
                         "busy": self.worker.current.id if self.worker.current else None,
                         "queue": len(queue_ids), "queue_ids": queue_ids, "queue_capacity": self.cfg.analysis.max_queue,
                         "done": self.worker.done, "restarts": self.worker.restarts,
                         "clips_pending": len(self._clips_pending),
                         "rejected": self.rejected_triggers,
                         "press_to_verdict_s": self._latencies()},
            "outputs": None if self._outputs is None else {**self._outputs, "calls_pruned_since_start": self._pruned_calls},
            "last_verdict": self.last_verdict(),
            "events": str(self.events.path),
        }

    # ------------------------------------------------------------------ reload
    def reload(self) -> None:
        """SIGHUP: re-read the config; apply what can change live without stopping the recording."""
        self.notifier.reloading()
        try:
            new = load_config(self.cfg.source)
        except ConfigError as exc:
            log_event(log, "reload_rejected", logging.ERROR, error=str(exc), problems="; ".join(exc.problems))
            self._announce(f"config reload refused: {exc.message}")
            self.notifier.ready()
            return
        old = self.cfg
        old_cams = {c.name: c for c in old.cameras}
        new_cams = {c.name: c for c in new.cameras}
        for name in set(old_cams) - set(new_cams):
            self.captures.pop(name).stop()
            self.recorders.close_camera(name)
        for name, cam in new_cams.items():
            prev = old_cams.get(name)
            if prev is None:
                self._start_capture(cam)
                continue
            structural = dataclasses.replace(prev, exposure_us=cam.exposure_us, gain_db=cam.gain_db, fps=cam.fps)
            if structural != cam:
                # Another device or frame size: restart this camera alone, into a new segment.
                self.captures.pop(name).stop()
                self.recorders.close_camera(name)
                self._start_capture(cam)
                continue
            svc = self.captures[name]
            svc.cfg = cam
            for ctl, v_old, v_new in (("exposure_us", prev.exposure_us, cam.exposure_us),
                                      ("gain_db", prev.gain_db, cam.gain_db), ("frame_rate_hz", prev.fps, cam.fps)):
                if v_old != v_new:
                    try:
                        svc.set_control(ctl, v_new)
                    except CourtsideError as exc:
                        log_event(log, "reload_control_failed", logging.WARNING, camera=name, control=ctl,
                                  error=str(exc))
        self.cfg = new
        self.recorders.rec_cfg = new.recording
        self.worker.update_config(new)
        if new.trigger != old.trigger:
            if self.bridge is not None:
                self.bridge.stop()
                self.bridge = None
            self._start_bridge()
        if new.console != old.console:
            if self.console is not None:
                self.console.stop()
                self.console = None
            self._start_console()
        log_event(log, "config_reloaded", cameras=len(self.captures))
        self.notifier.ready()

    # ------------------------------------------------------------------ socket commands
    def _register_commands(self) -> None:
        s = self.socket
        s.register("status", lambda req: self.status())
        s.register("trigger", lambda req: self.trigger(str(req.get("source", "cli")), req.get("t_ns")))
        s.register("cancel", lambda req: self.cancel_last(str(req.get("source", "cli"))))
        s.register("last", lambda req: self.last_verdict())
        s.register("verdict", lambda req: self.verdict(int(req.get("n", 0))))
        s.register("set", lambda req: self.set_control(str(req["camera"]), str(req["name"]), float(req["value"])))
        s.register("arm", lambda req: self._set_armed(True))
        s.register("disarm", lambda req: self._set_armed(False))
        s.register("reload", lambda req: (self.request_reload(), {"reloading": True})[1])
        s.register("log", lambda req: list(self.recent.lines)[-int(req.get("n", 20)):])

    def _set_armed(self, armed: bool) -> dict[str, Any]:
        self.armed = armed
        self._led("armed" if armed else "idle")
        log_event(log, "armed" if armed else "disarmed")
        return {"armed": armed}


def _default_bridge_factory(trigger_cfg: Any, on_trigger: Callable[[Any], None], on_cancel: Callable[[Any], None]) -> Any:
    from firmware_bridge.bridge import ButtonBridge

    def make(port: str) -> Any:
        return ButtonBridge(port, on_trigger=on_trigger, on_cancel=on_cancel, baud=trigger_cfg.baud,
                            heartbeat_timeout_s=trigger_cfg.heartbeat_timeout_s)

    if trigger_cfg.port == "sim":  # simulation on request: the virtual box on a pty
        from appliance.daemon.sim import SimButtonBridge

        return SimButtonBridge(make)
    return make(trigger_cfg.port)


def _default_console_factory(console_cfg: Any, backend: Any) -> Any:
    from appliance.console import Console

    if console_cfg.port == "sim":  # a pty; its tty is logged for picocom
        from appliance.daemon.sim import SimConsole

        return SimConsole(lambda fd: Console(fd, backend, baud=console_cfg.baud))
    return Console(console_cfg.port, backend, baud=console_cfg.baud)
