"""Faults on the synthetic court: a press during an analysis, a camera unplugged mid-rally, the
button box unplugged and replugged, and SIGHUP/SIGTERM to a real `courtside run` process."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from appliance.analysis.verdict import TOO_CLOSE, true_call
from appliance.daemon.status_socket import DaemonNotRunning, request
from appliance.daemon.sim import write_sim_calibration
from appliance.config import load_config
from appliance.outputs.events import read_events
from drivers.base import monotonic_ns
from tests.e2e.rig import Rig, accuracy_shortfall, model_available, sim_config, toml_text, until

ROOT = Path(__file__).resolve().parents[2]
needs_model = pytest.mark.skipif(not model_available(), reason="the ball detector model is not built yet (make model)")


def _finished(rig: Rig) -> list[dict[str, Any]]:
    return rig.payloads("verdict") + rig.payloads("error")


def _assert_right(rig: Rig, v: dict[str, Any], truth: Any) -> None:
    court = rig.cfg.court
    want = true_call(truth.distance_to_line_mm, court.line_width_mm, court.contact_radius_mm, court.line_touch)
    d = v.get("distance_to_line_mm")
    assert d is not None, v
    lo, hi = v["ci95_mm"]
    ok_call = v["verdict"] == want or (v["verdict"] == TOO_CLOSE and lo <= truth.distance_to_line_mm <= hi)
    if not ok_call or abs(d - truth.distance_to_line_mm) > 10.0:
        accuracy_shortfall([f"{v['verdict']} {d:+.1f} mm [{lo:+.1f}, {hi:+.1f}]; truth {want} "
                            f"{truth.distance_to_line_mm:+.1f} mm at x={truth.x_mm:.0f}"])


def test_a_press_during_an_analysis_is_queued_and_served_after_it(tmp_path: Path) -> None:
    with Rig(tmp_path, replay=False) as rig:
        b = rig.shot(rig.first_shot)
        rig.press_after(b)
        first = until(lambda: rig.payloads("trigger"), 5, "first trigger")[0]
        until(lambda: rig.sup.worker.busy, 5, "analysis busy")
        rig.box.press()  # while #1 is being analysed
        second = until(lambda: rig.payloads("trigger")[1:], 5, "second trigger")[0]
        assert rig.sup.worker.busy and rig.sup.worker.current.id == first["id"]
        assert second["position"] == 2  # behind the running analysis, not lost
        until(lambda: len(_finished(rig)) >= 2, 60, "both triggers served")
    done = [m["id"] for _, k, m in rig.seen if k in ("verdict", "error")]
    assert done == [first["id"], second["id"]]
    events = [e for e in read_events(tmp_path / "out") if e["kind"] == "verdict"]
    assert [e["id"] for e in events] == done
    assert events[1]["t_trigger_ns"] > events[0]["t_trigger_ns"]
    assert all(e["source"] == "button" for e in events)


@needs_model
def test_a_camera_knocked_since_its_calibration_is_found_before_the_next_call_and_said(tmp_path: Path, caplog) -> None:
    import logging

    caplog.set_level(logging.INFO, logger="courtside.daemon")
    with Rig(tmp_path, replay=False, knock_deg={"a": 0.3}, line_check_every_s=600.0) as rig:  # camera a tipped 0.3°
        # between calls, soon after the start, the live recording shows it
        (idle,) = rig.wait_kind("line_check", 1, 30)
        st = rig.sup.status()
        rig.press_after(rig.next_shot())
        call = rig.wait_kind("line_check", 2, 90)[1]  # ... and the call's own window too
    limit = rig.cfg.analysis.line_moved_mm
    for check in (idle, call):
        a, b = check["cameras"]["a"], check["cameras"]["b"]
        assert abs(a["offset_mm"]) > 5 * limit, check  # 0.3° there is ~40 mm across the line
        assert abs(b["offset_mm"]) <= limit, check  # the other camera stands as calibrated
    assert idle["id"] is None and call["id"] == rig.payloads("verdict")[0]["id"]
    said = [r.text for r in caplog.records if r.getMessage() == "announce" and "may have moved" in r.text]
    off = idle["cameras"]["a"]["offset_mm"]
    assert len(said) == 1 and said[0].startswith(f"camera a: the line lies {off:+.0f} mm from where its calibration "
                                                 "puts it (seen at "), said  # said once, before the call
    assert st["summary"].startswith(f"CAMERA MOVED? (a: line {off:+.0f} mm off); "), st["summary"]
    lines = [e for e in read_events(tmp_path / "out") if e["kind"] == "line_check"]
    assert [e.get("id") for e in lines] == [None, call["id"]] and lines[1]["cameras"]["a"] == call["cameras"]["a"]


@needs_model
def test_a_camera_unplugged_mid_rally_is_reopened_and_the_next_trigger_is_right(tmp_path: Path) -> None:
    with Rig(tmp_path, replay=False) as rig:
        cam = rig.sim.camera("a")
        lost = rig.shot(rig.first_shot)
        while monotonic_ns() < lost.t_ns:
            time.sleep(0.005)
        cam.unplug()  # mid-rally, at a bounce: that shot is lost to camera a
        until(lambda: rig.sup.captures["a"].status().state == "reconnecting", 5, "a reconnecting")
        assert "reconnecting: a" in request(rig.sock, "status")["summary"]
        time.sleep(0.8)
        cam.replug()
        until(lambda: rig.sup.captures["a"].status().reopens == 1 and rig.sup.captures["a"].healthy, 10, "a reopened")
        # Not first_shot + 2: its flight runs nearly along camera a's view and the bounce fit misses it
        # even on true ball centres (the ten-rally test keeps that shot); this test is about the reopen.
        b = rig.shot(rig.first_shot + 3)
        rig.press_after(b)
        (v,) = until(lambda: _finished(rig), 60, "verdict")
        st = request(rig.sock, "status")
    cam_a = next(c for c in st["cameras"] if c["name"] == "a")
    assert cam_a["recorder"]["segments_started"] == 2  # recording went on in a new segment
    ev = next(e for e in read_events(tmp_path / "out") if e.get("id") == v["id"] and e["kind"] == "verdict")
    assert {c["camera"]: c["frames"] > 0 for c in ev["cameras"]} == {"a": True, "b": True}
    _assert_right(rig, v, b)


def test_the_button_box_unplugged_and_replugged_still_triggers(tmp_path: Path) -> None:
    with Rig(tmp_path, replay=False) as rig:
        rig.box.unplug()
        until(lambda: not rig.sup.bridge.status().connected, 5, "box lost")
        assert request(rig.sock, "status")["button_box"]["connected"] is False
        time.sleep(0.5)
        rig.box.replug()
        until(lambda: rig.sup.bridge.status().connected, 10, "box back")
        assert rig.sup.bridge.status().reconnects == 1
        b = rig.shot(rig.first_shot + 1)
        t_press = rig.press_after(b)
        (trig,) = until(lambda: rig.payloads("trigger"), 5, "trigger from the replugged box")
        assert trig["source"] == "button"
        until(lambda: _finished(rig), 60, "trigger served")
    ev = next(e for e in read_events(tmp_path / "out") if e["kind"] == "verdict")
    assert abs(ev["t_trigger_ns"] - t_press) < 10_000_000  # press time on the host clock after the reboot


def _probe_frames(path: Path) -> int:
    out = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                          "stream=nb_read_frames", "-of", "csv=p=0", str(path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stderr.strip() == "", (path, out.stderr)
    return int(out.stdout.split()[0])


@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffprobe not installed")
def test_sighup_and_sigterm_on_a_real_courtside_run(tmp_path: Path) -> None:
    from hw_mocks.console_pty import ConsolePty

    cable = ConsolePty()
    data = sim_config(tmp_path, monotonic_ns(), cameras=("a",), console=cable.tty_path, replay=False)
    cfg_path = tmp_path / "courtside.toml"
    cfg_path.write_text(toml_text(data))
    for cam in load_config(cfg_path).cameras:
        write_sim_calibration(cam, cam.calibration)
    sock = data["daemon"]["socket"]
    log = open(tmp_path / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "--config", str(cfg_path), "run"],
                            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    operator = cable.operator(timeout_s=10)
    try:
        def streaming() -> bool:
            try:
                cams = request(sock, "status")["cameras"]
                return bool(cams) and cams[0]["state"] == "streaming"
            except DaemonNotRunning:
                return proc.poll() is not None
        until(streaming, 30, "daemon streaming")
        assert proc.poll() is None
        time.sleep(1.0)
        # `courtside status` and the console's `status` show the same facts.
        cli = subprocess.run([sys.executable, "-m", "appliance.cli", "status", "--socket", sock],
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert cli.returncode == 0, cli.stderr
        operator.send("status\r")
        operator.expect(r"last verdict:[^\r\n]*")
        console = operator.before + operator.match.group(0)
        for pattern in (r"camera a \[streaming, \d+ frames, 0 reopens\]: [\d.]+ fps, 0 dropped, "
                        r"shutter 1/500 s \(2000 (u|µ)s\), gain 0\.0 dB",
                        r"written \d+, dropped 0", r"queue 0/16, done 0, restarts 0", r"last verdict: none yet"):
            assert re.search(pattern, cli.stdout), (pattern, cli.stdout)
            assert re.search(pattern, console), (pattern, console)
        # SIGHUP: a new shutter applies live, the recording goes on in the same segment.
        data["cameras"][0]["exposure_us"] = 1000.0
        cfg_path.write_text(toml_text(data))
        proc.send_signal(signal.SIGHUP)
        until(lambda: request(sock, "status")["cameras"][0]["exposure_us"] == 1000.0, 10, "exposure reloaded")
        st = request(sock, "status")["cameras"][0]
        assert st["reopens"] == 0 and st["recorder"]["segments_started"] == 1
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)  # during recording
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        log.close()
        cable.close()
    segs = sorted((tmp_path / "rec" / "a").glob("*.ts"))
    assert segs
    assert all(_probe_frames(s) > 10 for s in segs)
    assert not Path(sock).exists()
    text = (tmp_path / "daemon.log").read_text()
    assert "config_reloaded" in text and "daemon_stopped" in text and "Traceback" not in text


def test_sim_ports_give_the_daemon_its_own_button_box_and_console(tmp_path: Path) -> None:
    import pexpect.fdpexpect

    from appliance.config import parse_config
    from appliance.daemon.notify import Notifier
    from appliance.daemon.sim import SimCameras
    from appliance.daemon.supervisor import Supervisor

    data = sim_config(tmp_path, monotonic_ns(), cameras=("a",), button="sim", console="sim", replay=False)
    sim = SimCameras()
    sup = Supervisor(parse_config(data), opener=sim.opener, notifier=Notifier(address=""))
    seen: list[str] = []
    sup.listeners.append(lambda kind, p: seen.append(kind))
    import threading

    th = threading.Thread(target=sup.run, daemon=True)
    th.start()
    try:
        until(lambda: sup.bridge is not None and sup.bridge.status().connected, 15, "sim box connected")
        tty = until(lambda: sup.status()["console"].get("tty"), 5, "console tty")
        fd = os.open(tty, os.O_RDWR | os.O_NOCTTY)
        try:
            term = pexpect.fdpexpect.fdspawn(fd, timeout=10, encoding="ascii", codec_errors="replace")
            term.send("status\r")
            term.expect(r"button box: state=connected")
            sup.bridge.press()
            until(lambda: "trigger" in seen, 5, "trigger from the sim box")
            term.expect(r"#1 ")  # the call (or why there is none) is announced on the console
        finally:
            os.close(fd)
    finally:
        sup.request_stop()
        th.join(30)
        sim.close()
    assert not th.is_alive()
