"""The daemon's supervision end to end with real recorders, the real analysis process, the real
socket and a fake service manager: READY/STATUS/WATCHDOG, trigger queueing and cancel,
events.jsonl, camera unplug → reopen into a new segment, live controls, reload, clean stop."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from appliance.config import parse_config
from appliance.daemon.notify import Notifier
from appliance.daemon.status_socket import DaemonError, request
from appliance.daemon.supervisor import Supervisor
from appliance.outputs.events import read_events
from drivers.base import monotonic_ns
from tests.e2e.fakes import PluggableCamera


def _config(tmp: Path, **daemon: Any) -> dict[str, Any]:
    return {
        "cameras": [{"name": "a", "driver": "mock", "width": 160, "height": 96, "fps": 25}],
        "recording": {"dir": str(tmp / "rec"), "segment_s": 30, "preset": "ultrafast"},
        "trigger": {"port": "", "before_s": 0.6, "after_s": 0.2},
        "console": {"port": ""},
        "outputs": {"dir": str(tmp / "out"), "replay": False},
        "daemon": {"socket": str(tmp / "d.sock"), "watchdog_no_frames_s": 1.0, "reopen_backoff_max_s": 1.0, **daemon},
    }


class Daemon:
    def __init__(self, tmp: Path, notify_addr: str | None = None, outputs: dict[str, Any] | None = None,
                 camera: dict[str, Any] | None = None) -> None:
        PluggableCamera.plugged.clear()
        self.tmp = tmp
        self.cfg_path = tmp / "courtside.toml"
        self.data = _config(tmp)
        self.data["outputs"].update(outputs or {})
        self.data["cameras"][0].update(camera or {})
        self.write_config()
        from appliance.config import load_config

        cfg = load_config(self.cfg_path)
        notifier = Notifier(address=notify_addr or "", watchdog_usec="1000000" if notify_addr else "",
                            watchdog_pid="")
        self.sup = Supervisor(cfg, opener=lambda c: PluggableCamera(c.name, fps=c.fps), notifier=notifier)
        self.seen: list[tuple[float, str, dict[str, Any]]] = []
        self.sup.listeners.append(lambda kind, p: self.seen.append((time.monotonic(), kind, p)))
        self.thread = threading.Thread(target=self.sup.run, daemon=True)
        self.sock = str(tmp / "d.sock")

    def write_config(self) -> None:
        lines = []
        for cam in self.data["cameras"]:
            lines.append("[[cameras]]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in cam.items()]
        for section in ("recording", "trigger", "console", "outputs", "daemon"):
            lines.append(f"[{section}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in self.data[section].items()]
        self.cfg_path.write_text("\n".join(lines) + "\n")

    def __enter__(self) -> "Daemon":
        self.thread.start()
        _until(lambda: Path(self.sock).exists(), 10)
        _until(lambda: "a" in self.sup.captures and self.sup.captures["a"].ever_streamed.is_set(), 10)
        return self

    def __exit__(self, *exc: object) -> None:
        self.sup.request_stop()
        self.thread.join(30)
        assert not self.thread.is_alive()

    def wait_kind(self, kind: str, n: int = 1, timeout: float = 20.0) -> list[dict[str, Any]]:
        _until(lambda: len([s for s in self.seen if s[1] == kind]) >= n, timeout)
        return [p for _, k, p in self.seen if k == kind]


def _until(cond: Any, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.05)


@pytest.fixture(autouse=True)
def _clean_plugs() -> Iterator[None]:
    yield
    PluggableCamera.plugged.clear()


def test_ready_status_and_watchdog_only_while_healthy(tmp_path: Path) -> None:
    addr = str(tmp_path / "notify.sock")
    mgr = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    mgr.bind(addr)
    mgr.settimeout(0.1)
    got: list[tuple[float, str]] = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            try:
                got.append((time.monotonic(), mgr.recv(4096).decode()))
            except socket.timeout:
                pass

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    with Daemon(tmp_path, notify_addr=addr) as d:
        t0 = time.monotonic()
        time.sleep(3.0)
        healthy = [m for m in got if m[0] >= t0]
        ready = [m for _, m in got if m.startswith("READY=1")]
        assert len(ready) == 1 and "1/1 cameras streaming" in ready[0]
        pings = [t for t, m in healthy if m == "WATCHDOG=1"]
        # WATCHDOG_USEC = 1 s → a ping every 0.5 s (the loop ticks at 4 Hz).
        assert 4 <= len(pings) <= 8, pings
        # the loop wakes for each ping (Supervisor._sleep_s): 0.5 s apart, however its ticks fall
        assert max(b - a for a, b in zip(pings, pings[1:])) < 0.9, [round(b - a, 3) for a, b in zip(pings, pings[1:])]
        # A dead capture thread is a part that no longer works: no more pings, STATUS says why.
        t_dead = time.monotonic()
        d.sup.captures["a"]._stop.set()
        _until(lambda: not d.sup.captures["a"]._thread.is_alive(), 5)
        t1 = time.monotonic() + 0.3
        time.sleep(2.0)
        later = [m for t, m in got if t >= t1]
        assert "WATCHDOG=1" not in later, later
        assert any(m.startswith("STATUS=UNHEALTHY") and "a capture thread dead" in m
                   for t, m in got if t >= t_dead), [m for t, m in got if t >= t_dead]
    stop.set()
    listener.join(2)
    assert got[-1][1] == "STOPPING=1", got[-3:]
    mgr.close()


def test_triggers_queue_in_order_events_are_durable_and_cancel_is_recorded(tmp_path: Path) -> None:
    with Daemon(tmp_path) as d:
        time.sleep(1.0)
        r1 = request(d.sock, "trigger", source="cli")
        r2 = request(d.sock, "trigger", source="cli")  # arrives while #1 is being analysed
        assert (r1["id"], r2["id"]) == (1, 2)
        st = request(d.sock, "status")
        assert st["analysis"]["queue"] + (1 if st["analysis"]["busy"] else 0) >= 1
        verdicts = d.wait_kind("verdict", 2)
        assert [v["id"] for v in verdicts] == [1, 2]
        # Every verdict was in events.jsonl before it was announced to listeners.
        events = [e for e in read_events(tmp_path / "out") if e["kind"] == "verdict"]
        assert [e["id"] for e in events] == [1, 2]
        for e in events:
            assert e["cameras"][0]["frames"] >= 0.6 * 25 * 0.8  # the window before the press was extracted
            assert e["cameras"][0]["complete"] is True  # the "after" part was waited for
            assert e["t_trigger_ns"] <= e["cameras"][0]["t_last_ns"]
            # what the operator waited: at least the window's "after" part, well under the queue's worst
            assert 0.2 <= e["press_to_verdict_s"] < 30.0, e["press_to_verdict_s"]
        assert request(d.sock, "status")["analysis"]["ready"] is True  # it measured: it has warmed up
        lat = request(d.sock, "status")["analysis"]["press_to_verdict_s"]  # this run's, for the status views
        assert lat["calls"] == 2 and lat["max"] == max(e["press_to_verdict_s"] for e in events)
        # each call's footage is kept; an uncalibrated camera's cannot be measured again, so no command
        windows = d.wait_kind("window", 2)
        assert [w["id"] for w in windows] == [1, 2] and all("measure" not in w and not w.get("errors") for w in windows)
        assert all(Path(w["clips"]["a"]).stat().st_size > 0 for w in windows)
        res = request(d.sock, "cancel", source="cli")
        assert res == {"id": 2, "was": "done"}
        assert any(e["kind"] == "cancel" and e["id"] == 2 for e in read_events(tmp_path / "out"))
        # the console's `calls`: the last calls from events.jsonl, the cancelled one said so
        from appliance.daemon.backend import SupervisorBackend

        listed = SupervisorBackend(d.sup).recent_calls(5)
        assert [line.split()[0] for line in listed] == ["#1", "#2"] and "CANCELLED" in listed[1], listed
        # Disarmed: a trigger is refused with a hint, not lost silently.
        request(d.sock, "disarm")
        with pytest.raises(DaemonError, match="disarmed"):
            request(d.sock, "trigger")
        request(d.sock, "arm")


def test_the_oldest_calls_files_make_room_under_the_outputs_limit_and_status_shows_the_directory(tmp_path: Path) -> None:
    from appliance.daemon.cli_status import format_status
    from appliance.outputs.events import EventLog

    out = tmp_path / "out"
    log = EventLog(out)
    for call in (1, 2, 3):  # an earlier season's calls, 1 MB of footage each
        log.append({"kind": "verdict", "id": call, "verdict": "IN"})
        (out / f"{call:06d}_a.ts").write_bytes(b"\0" * 1024 * 1024)
        (out / f"{call:06d}_report.png").write_bytes(b"\0" * 1024)
    with Daemon(tmp_path, outputs={"max_mb": 2}) as d:
        # at start: 3 MB against 2 MB, so the two oldest calls' footage goes (their reports fit)
        pruned = d.wait_kind("pruned", 1)[0]
        assert pruned["calls"] == [1, 2] and pruned["files"] == ["000001_a.ts", "000002_a.ts"]
        assert request(d.sock, "trigger", source="cli")["id"] == 4
        d.wait_kind("window", 1)
        _until(lambda: (request(d.sock, "status").get("outputs") or {}).get("calls") == 4, 20)
        st = request(d.sock, "status")
        assert st["outputs"]["bytes"] <= st["outputs"]["max_bytes"] == 2 * 1024 * 1024
        assert st["outputs"]["calls_pruned_since_start"] == 2
        assert "  outputs: 1 of 2 MB, 4 calls, 2 oldest calls pruned since start" in format_status(st)
    lines = [e for e in read_events(out) if e["kind"] == "pruned"]
    assert len(lines) == 1 and lines[0]["calls"] == [1, 2] and lines[0]["freed_bytes"] == 2 * 1024 * 1024
    left = {p.name for p in out.iterdir()}
    assert {"000001_report.png", "000002_report.png", "000003_a.ts", "000004_a.ts", "events.jsonl"} <= left
    assert not {"000001_a.ts", "000002_a.ts"} & left


def test_a_calibration_that_cannot_measure_the_camera_is_announced_at_start_not_at_the_first_press(tmp_path: Path,
                                                                                                    caplog) -> None:
    import logging

    from appliance.daemon.cli_status import format_status

    caplog.set_level(logging.INFO, logger="courtside.daemon")
    missing = tmp_path / "calib_a.json"
    with Daemon(tmp_path, camera={"calibration": str(missing)}) as d:
        _until(lambda: (request(d.sock, "status")["cameras"][0].get("calibration") or {}).get("state") == "unusable", 20)
        st = request(d.sock, "status")
        assert st["summary"].startswith("CANNOT MEASURE (a: calibration unusable); 1/1 cameras streaming"), st["summary"]
        assert f"    calibration: UNUSABLE: no calibration file at {missing} (run courtside calibrate" in format_status(st)
        said = [r.text for r in caplog.records if r.getMessage() == "announce" and "CANNOT BE MEASURED" in r.text]
        assert said == [f"camera a: CALLS CANNOT BE MEASURED: no calibration file at {missing} "
                        "(run courtside calibrate --marks marks.json --out calib.json)"]
        assert st["healthy"]  # no fault for the watchdog: a restart mends no calibration file
        # a broken file put in its place is found at the next check (after a call), and said once more
        missing.write_text("{}")
        request(d.sock, "trigger", source="cli")
        _until(lambda: any(k in ("verdict", "error") for _, k, _ in d.seen), 20)  # its camera not measured
        _until(lambda: len([r for r in caplog.records if r.getMessage() == "announce"
                            and "CANNOT BE MEASURED" in r.text]) == 2, 20)
        assert "calibration" in request(d.sock, "status")["cameras"][0]["calibration"]["error"]


def test_unplugged_camera_is_reopened_into_a_new_segment_and_the_next_trigger_works(tmp_path: Path, caplog) -> None:
    import logging

    caplog.set_level(logging.INFO, logger="courtside.daemon")
    with Daemon(tmp_path) as d:
        time.sleep(1.0)
        PluggableCamera.plugged["a"] = False
        _until(lambda: d.sup.captures["a"].status().state == "reconnecting", 5)
        assert "reconnecting: a" in request(d.sock, "status")["summary"]
        time.sleep(1.0)
        PluggableCamera.plugged["a"] = True
        _until(lambda: d.sup.captures["a"].status().reopens == 1 and d.sup.captures["a"].healthy, 10)
        time.sleep(1.0)
        rec = request(d.sock, "status")["cameras"][0]["recorder"]
        assert rec["segments_started"] == 2
        request(d.sock, "trigger")
        (v,) = d.wait_kind("verdict", 1)
        ev = next(e for e in read_events(tmp_path / "out") if e.get("id") == v["id"] and e["kind"] == "verdict")
        assert ev["cameras"][0]["frames"] > 10
    # the operator's console was told when it went and when it came back, once each
    said = [r.text for r in caplog.records if r.getMessage() == "announce" and r.text.startswith("camera a:")]
    assert len(said) == 2 and said[0].startswith("camera a: lost (") and said[0].endswith("); reconnecting"), said
    assert said[1].startswith("camera a: streaming again after ") and said[1].endswith("recording into a new segment"), said


def test_a_recorder_paused_by_a_full_disk_is_announced_and_its_resumption_too(tmp_path: Path, caplog) -> None:
    import logging

    caplog.set_level(logging.INFO, logger="courtside.daemon")
    with Daemon(tmp_path) as d:
        real = d.sup.recorders.stats
        full = {"on": True, "lost": 0}

        def stats(camera: str) -> dict[str, Any] | None:  # the recorder's own disk-full state, as it reports it
            st = real(camera)
            if st is not None and full["on"]:
                full["lost"] += 1
                st.update(disk_full=True, disk_free_bytes=10**8, dropped_disk_full=full["lost"])
            return st

        d.sup.recorders.stats = stats
        _until(lambda: request(d.sock, "status")["summary"].startswith("NOT RECORDING (a: disk full); 1/1 cameras"), 5)
        assert request(d.sock, "status")["healthy"] is True  # a restart frees no disk: not the watchdog's to fix
        full["on"] = False
        _until(lambda: "NOT RECORDING" not in request(d.sock, "status")["summary"], 5)
    said = [r.text for r in caplog.records if r.getMessage() == "announce"]
    paused = [t for t in said if "NOT RECORDING" in t]
    assert len(paused) == 1 and paused[0].startswith("camera a: NOT RECORDING, the disk is full (0.1 GB free"), said
    assert len([t for t in said if t.startswith("camera a: recording again after")]) == 1, said


def test_a_call_the_events_log_cannot_take_is_still_announced_and_says_it_is_not_saved(tmp_path: Path, caplog) -> None:
    import logging

    from appliance.outputs.events import EventLogError

    caplog.set_level(logging.INFO, logger="courtside.daemon")
    with Daemon(tmp_path) as d:
        real = d.sup.events.append

        def append(event: dict[str, Any]) -> None:
            if event.get("kind") == "verdict":
                raise EventLogError("cannot write events.jsonl: No space left on device", hint="free space")
            real(event)

        d.sup.events.append = append
        time.sleep(0.8)
        n = request(d.sock, "trigger", source="cli")["id"]
        d.wait_kind("verdict", 1)
    said = [r.text for r in caplog.records if r.getMessage() == "announce" and r.text.startswith(f"#{n} ")]
    assert len(said) == 1 and said[0].endswith("(NOT SAVED: " + str(tmp_path / "out" / "events.jsonl")
                                               + " could not be written; see the log)"), said
    assert not [e for e in read_events(tmp_path / "out") if e["kind"] == "verdict"]


def test_controls_apply_live_and_sighup_reload_keeps_recording(tmp_path: Path) -> None:
    with Daemon(tmp_path) as d:
        applied = request(d.sock, "set", camera="a", name="gain_db", value=6.0)
        assert applied == pytest.approx(6.0)
        with pytest.raises(DaemonError, match="out of range"):
            request(d.sock, "set", camera="a", name="exposure_us", value=1e7)
        before = request(d.sock, "status")["cameras"][0]
        d.data["cameras"][0]["exposure_us"] = 1000.0
        d.write_config()
        d.sup.request_reload()
        _until(lambda: request(d.sock, "status")["cameras"][0]["exposure_us"] == 1000.0, 5)
        after = request(d.sock, "status")["cameras"][0]
        assert after["reopens"] == 0 and after["recorder"]["segments_started"] == before["recorder"]["segments_started"]
        # A broken file is refused; the daemon keeps its running config.
        d.cfg_path.write_text("[[cameras]]\nname = 3\n")
        d.sup.request_reload()
        time.sleep(0.8)
        assert request(d.sock, "status")["healthy"]


def test_a_stop_records_the_triggers_it_did_not_measure_with_the_commands_that_measure_them(tmp_path: Path, capsys,
                                                                                              caplog) -> None:
    import logging

    from appliance.cli import main

    caplog.set_level(logging.INFO, logger="courtside.daemon")
    with Daemon(tmp_path) as d:
        time.sleep(1.0)
        ids = [request(d.sock, "trigger", source="cli")["id"] for _ in range(3)]  # #2 and #3 wait behind #1
        # A clip that fails (as the replay renderer reports it) is logged with the way to make it again.
        d.sup._on_analysis({"id": ids[0], "stage": "replay_failed", "error": "renderer died", "hint": "see the log"})
        d.sup._clips_pending.add(ids[1])  # as if #2's clip were still rendering when the stop comes
    failed = [e for e in read_events(tmp_path / "out") if e["kind"] == "replay_failed"]
    assert [e["id"] for e in failed] == [ids[0], ids[1]]
    assert "courtside clip a --until " in failed[0]["remake"]
    assert "stopped" in failed[1]["error"] and "courtside clip a --until " in failed[1]["hint"]
    said = [r.text for r in caplog.records if r.getMessage() == "announce" and "replay clip not made" in r.text]
    assert said[0] == f"#{ids[0]} replay clip not made: renderer died (the call stands; events.jsonl says how to make it)"
    events = {e["id"]: e for e in read_events(tmp_path / "out") if e["kind"] == "verdict"}
    assert sorted(events) == ids  # every trigger has its line, measured or not
    unmeasured = [e for e in events.values() if e["verdict"] == "NOT_MEASURED"]
    assert unmeasured and all(e["reason"] == "daemon_stopped" for e in unmeasured), events
    e = unmeasured[-1]
    assert e["window"]["cameras"] == ["a"] and e["window"]["last_s"] == pytest.approx(0.8)
    assert "courtside clip a --until " in e["hint"]
    # The hint's own command cuts the window out of the recording the stop closed.
    clip = tmp_path / "by_hand.ts"
    assert main(["clip", "a", "--until", e["window"]["until"], "--last", "0.8s", "--out", str(clip),
                 "--dir", str(tmp_path / "rec")]) == 0
    assert "frames" in capsys.readouterr().out and clip.stat().st_size > 0


def test_the_next_start_measures_the_triggers_a_stop_or_a_crash_left_unmeasured(tmp_path: Path) -> None:
    from appliance.outputs.events import EventLog
    from appliance.recording.index import current_boot_id

    with Daemon(tmp_path) as d:
        time.sleep(1.5)
        ids = [request(d.sock, "trigger", source="cli")["id"] for _ in range(3)]
    first = list(read_events(tmp_path / "out"))
    stopped = [e["id"] for e in first if e["kind"] == "verdict" and e["verdict"] == "NOT_MEASURED"]
    assert stopped and set(stopped) <= set(ids)
    assert sorted(e["id"] for e in first if e["kind"] == "trigger") == ids  # each journalled when it came
    # What a kill -9 leaves: a journalled trigger without a verdict (this boot, inside the recording),
    # and one journalled on an earlier boot.
    t_press = next(e for e in first if e["kind"] == "trigger")["t_trigger_ns"] - 300_000_000
    log = EventLog(tmp_path / "out")
    log.append({"kind": "trigger", "id": 10, "source": "button", "t_trigger_ns": t_press, "t_received_ns": t_press,
                "wall_time": time.time() - 5.0, "boot_id": current_boot_id().hex()})
    log.append({"kind": "trigger", "id": 11, "source": "button", "t_trigger_ns": 5, "t_received_ns": 5,
                "wall_time": time.time() - 86400.0, "boot_id": "00" * 16})
    # ... and one that two starts already tried (its measurement took the daemon down each time).
    log.append({"kind": "trigger", "id": 12, "source": "button", "t_trigger_ns": t_press, "t_received_ns": t_press,
                "wall_time": time.time() - 5.0, "boot_id": current_boot_id().hex()})
    for attempt in (1, 2):
        log.append({"kind": "recovery", "id": 12, "attempt": attempt})
    # ... and a replay clip the stop left unwritten (its job file beside the events).
    from appliance.daemon.replay_worker import save_job
    from appliance.outputs.replay import ReplaySettings
    from tests.unit.test_replay import _rally

    clip = tmp_path / "out" / "000009_replay.mp4"  # of a call the first run made (no trigger of its own here)
    save_job(9, _rally(20.0, "OUT"), str(clip), ReplaySettings(width=160, height=90, fps=25.0))
    with Daemon(tmp_path) as d2:
        got = d2.wait_kind("verdict", len(stopped) + 1, timeout=60.0)
        assert sorted(v["id"] for v in got) == sorted(stopped + [10])
        assert request(d2.sock, "trigger")["id"] == 13  # ids go on after the journal's
        (clip_msg,) = d2.wait_kind("replay", 1, timeout=60.0)
        assert request(d2.sock, "status")["analysis"]["clips_pending"] == 0  # none left pending once it is written
    assert clip_msg["path"] == str(clip) and clip.stat().st_size > 0
    assert [e["resumed"] for e in read_events(tmp_path / "out") if e["kind"] == "replay" and e["id"] == 9] == [True]
    last = {}
    for e in read_events(tmp_path / "out"):
        if e["kind"] == "verdict":
            last[e["id"]] = e  # a later line for the same id supersedes the NOT_MEASURED of the stop
    for tid in stopped + [10]:
        e = last[tid]
        assert e["recovered"] is True and e["verdict"] != "NOT_MEASURED", e
        assert e["cameras"][0]["frames"] > 5  # its window came out of the earlier run's recording
    assert last[11]["verdict"] == "NOT_MEASURED" and last[11]["reason"] == "recorded_before_reboot"
    assert "courtside clip a --until " in last[11]["hint"]
    assert last[12]["verdict"] == "NOT_MEASURED" and last[12]["reason"] == "recovery_failed"
    assert [e["attempt"] for e in read_events(tmp_path / "out") if e["kind"] == "recovery" and e["id"] == 10] == [1]


@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffprobe not installed")
def test_stop_closes_every_segment_decodable(tmp_path: Path) -> None:
    with Daemon(tmp_path) as d:
        time.sleep(1.0)
        PluggableCamera.plugged["a"] = False  # a second segment, so more than one file is checked
        time.sleep(1.5)
        PluggableCamera.plugged["a"] = True
        _until(lambda: d.sup.captures["a"].status().reopens == 1, 10)
        time.sleep(1.0)
    segs = sorted((tmp_path / "rec" / "a").glob("*.ts"))
    assert len(segs) == 2
    for seg in segs:
        out = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                              "stream=nb_read_frames", "-of", "csv=p=0", str(seg)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and out.stderr.strip() == "", out.stderr
        assert int(out.stdout.split()[0]) > 10
    assert not (tmp_path / "d.sock").exists()


# ---------------------------------------------------------------------------- on the synthetic court
from appliance.analysis.verdict import TOO_CLOSE, true_call  # noqa: E402
from tests.e2e.rig import Rig, accuracy_shortfall, model_available, until  # noqa: E402

needs_model = pytest.mark.skipif(not model_available(), reason="the ball detector model is not built yet (make model)")
RALLIES = 10
TOLERANCE_MM = 10.0


@needs_model
def test_ten_rallies_pressed_on_the_button_are_all_called_right(tmp_path: Path, capsys) -> None:
    with Rig(tmp_path) as rig:
        truths = [rig.shot(rig.first_shot + i) for i in range(RALLIES)]
        assert all(b.seen_by for b in truths)  # every shot is seen by a camera (the seed is chosen so)
        pressed = [rig.press_after(b) for b in truths]
        until(lambda: len(rig.payloads("verdict")) + len(rig.payloads("error")) >= RALLIES, 240, "every press served")  # slow on a loaded host
        assert rig.payloads("error") == []
        verdicts = rig.payloads("verdict")
        measured = [v for v in verdicts if v.get("distance_to_line_mm") is not None]
        rig.wait_kind("replay", len(measured), 60)
        rig.wait_kind("window", len(verdicts), 30)
        st = rig.sup.status()
        # the presses in seconds of the daemon's uptime, beside a camera's longest wait if it dropped frames
        press_s = [round(st["uptime_s"] - (monotonic_ns() - t) / 1e9, 1) for t in pressed]
    assert all(c["longest_read_gap_at_s"] is not None and 0 < c["longest_read_gap_at_s"] <= st["uptime_s"]
               for c in st["cameras"]), st["cameras"]
    # the clips render after their verdicts, on their own process; status counts those not yet written
    assert st["analysis"]["clips_pending"] == 0, st["analysis"]
    triggers = rig.payloads("trigger")
    assert [t["source"] for t in triggers] == ["button"] * RALLIES
    court = rig.cfg.court
    problems = []
    wrong = []  # wrong calls: a failure whatever the accuracy (none in the two-camera bench's 382 shots, detector v7)
    rows = []  # every shot, printed (pytest -rP shows it) so a run reports its errors per shot
    for truth, v, t_pin in zip(truths, sorted(verdicts, key=lambda v: v["id"]), pressed):
        d = v.get("distance_to_line_mm")
        # how late the press, and so the window, came on a loaded host (bench.rig_phases draws it on time)
        late = f"pressed {(t_pin - truth.t_ns) / 1e6:.0f} ms after the bounce"
        per_cam = ", ".join(f"{c['camera']} {c.get('verdict')} {(c.get('bounce') or {}).get('distance_to_line_mm')}"
                            for c in v.get("cameras") or [])
        want = true_call(truth.distance_to_line_mm, court.line_width_mm, court.contact_radius_mm, court.line_touch)
        if d is None:
            problems.append(f"#{v['id']}: {v['verdict']} ({v.get('reason')}; {per_cam}); truth "
                            f"{truth.distance_to_line_mm:+.1f} mm at x={truth.x_mm:.0f} seen by {truth.seen_by}; {late}")
            continue
        lo, hi = v["ci95_mm"]
        ok_call = v["verdict"] == want or (v["verdict"] == TOO_CLOSE and lo <= truth.distance_to_line_mm <= hi)
        by = "+".join(v["called_by"]) + " joint" if v.get("joint") else v["camera"]
        rows.append(f"#{v['id']}: {v['verdict']} {d:+.1f} mm by {by}, truth {want} {truth.distance_to_line_mm:+.1f} mm "
                    f"at x={truth.x_mm:.0f}: error {d - truth.distance_to_line_mm:+.1f} mm ({per_cam}; {late})")
        shot = (f"#{v['id']}: {v['verdict']} {d:+.1f} mm [{lo:+.1f}, {hi:+.1f}] by {by}; truth {want} "
                f"{truth.distance_to_line_mm:+.1f} mm at x={truth.x_mm:.0f} seen by {truth.seen_by} ({per_cam}; {late})")
        if v["verdict"] not in (want, TOO_CLOSE):  # IN called OUT or OUT called IN: never an accuracy shortfall
            wrong.append(shot)
        if not ok_call or abs(d - truth.distance_to_line_mm) > TOLERANCE_MM:
            problems.append(shot)
    # No frame dropped by capture, none by the recorders (reported with the accuracy, last: either
    # must not hide the other).
    dropped = [f"camera {c['name']}: {c['frames_dropped']} frames dropped by capture (longest wait between two "
               f"frames read {c['longest_read_gap_ms']} ms, ending {c['longest_read_gap_at_s']} s after the daemon's "
               f"start; presses at {press_s}; the mock sensor ran up to {c['extra'].get('render_late_max_ms')} ms late, "
               f"which is not counted), recorder {c['recorder']}"
               for c in st["cameras"] if c["frames_dropped"] or c["recorder"]["dropped_by_queue"]
               or c["recorder"]["dropped_disk_full"]]
    # events.jsonl: one durable verdict per press with everything a reviewer needs, and its replay.
    events = read_events(tmp_path / "out")
    by_kind: dict[str, list[dict[str, Any]]] = {}
    for e in events:
        by_kind.setdefault(e["kind"], []).append(e)
    assert [e["id"] for e in by_kind["verdict"]] == [v["id"] for v in sorted(verdicts, key=lambda v: v["id"])]
    for e, t_pin in zip(by_kind["verdict"], pressed):
        assert e["source"] == "button"
        assert abs(e["t_trigger_ns"] - t_pin) < 10_000_000  # the press itself on the host clock, not the arrival
        for key in ("camera", "verdict", "timings_ms", "cameras"):
            assert e.get(key) is not None, (key, e)
        if e.get("distance_to_line_mm") is not None:
            assert e["ci95_mm"] and Path(e["report"]).stat().st_size > 0 and e["replay"], e
        assert {c["camera"] for c in e["cameras"]} == {"a", "b"}
        assert isinstance(e.get("joint"), bool)
        if e["joint"]:  # the event's bounce is the joint one; each camera's own stays in "cameras"
            assert e["bounce"]["method"] == "joint" and e["bounce"]["distance_to_line_mm"] == e["distance_to_line_mm"], e
    # shots both cameras measured are called from one flight fitted to both cameras' centres
    both = [e for e in by_kind["verdict"] if sum(bool(c.get("bounce")) for c in e["cameras"]) == 2]
    assert not both or any(e["joint"] and set(e["called_by"]) == {"a", "b"} for e in both), \
        [(e["id"], e.get("called_by"), e.get("joint")) for e in both]
    assert sorted(e["id"] for e in by_kind["replay"]) == [e["id"] for e in by_kind["verdict"] if e.get("replay")]
    assert all(Path(e["path"]).stat().st_size > 0 for e in by_kind["replay"])
    # the line where each camera's calibration puts it, in every call's window: no camera was knocked
    limit = rig.cfg.analysis.line_moved_mm
    assert sorted(e["id"] for e in by_kind["line_check"] if "id" in e) == [e["id"] for e in by_kind["verdict"]]
    for e in by_kind["line_check"]:  # the calls' and any made between calls on the live recording
        # (one between calls gives way to a trigger before its next camera)
        assert set(e["cameras"]) == {"a", "b"} or ("id" not in e and set(e["cameras"]) <= {"a", "b"}), e
        assert all(ck["offset_mm"] is not None and abs(ck["offset_mm"]) <= limit for ck in e["cameras"].values()), e
    # each call's footage, kept beside its report with the calibration it was measured with
    assert sorted(e["id"] for e in by_kind["window"]) == [e["id"] for e in by_kind["verdict"]]
    for w in by_kind["window"]:
        assert set(w["clips"]) == set(w["calibrations"]) == {"a", "b"} and "errors" not in w, w
        assert all(Path(p).stat().st_size > 0 and Path(p).with_suffix(".idx").is_file() for p in w["clips"].values())
    # ... from which its command makes the same call again (the first call both cameras measured)
    again = next((e for e in both if e.get("distance_to_line_mm") is not None), None)
    if again is not None:
        import shlex

        from appliance.cli import main as cli_main

        w = next(w for w in by_kind["window"] if w["id"] == again["id"])
        capsys.readouterr()
        assert cli_main(shlex.split(w["measure"])[1:] + ["--json"]) == 0
        redo = json.loads(capsys.readouterr().out)
        assert redo["verdict"] == again["verdict"], (redo, again)
        assert abs(redo["bounce"]["distance_to_line_mm"] - again["distance_to_line_mm"]) < 1.0, (redo["bounce"], again)
    # `courtside calls` lists every call of the run as the console announced it, with its files there
    from appliance.cli import main as cli_main
    from appliance.outputs.calls import verdict_line

    capsys.readouterr()
    assert cli_main(["calls", "--dir", str(tmp_path / "out")]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert len(listed) == len(verdicts)
    for line, e in zip(listed, by_kind["verdict"]):
        assert f"  {verdict_line(e['id'], e)}  [" in line and "footage" in line and "(" not in line.rsplit("]", 1)[1], line
    # printed here, after the checks that read capsys (pytest -rP shows it): each shot's error
    print("\n".join(rows))
    print("the mock sensors ran up to " + ", ".join(f"{c['extra'].get('render_late_max_ms')} ms ({c['name']})"
                                                    for c in st["cameras"]) + " behind a real sensor's clock")
    assert not dropped, "\n".join(dropped)
    assert not wrong, "wrong calls:\n" + "\n".join(wrong)
    # Last, so that a measurement that is not accurate enough yet does not hide the checks above.
    accuracy_shortfall(problems, tmp_path, rows)
