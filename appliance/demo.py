"""`make demo`: the appliance on mocked hardware, end to end, the way an operator uses it.

The demo plays the hardware around the daemon: it makes the virtual button box and the console
cable (ptys), calibrates each mock camera from court marks clicked with 0.5 px noise (as an
installer would), starts `courtside run` as a child process (exactly what systemd starts), waits
for a bounce of the synthetic rally, presses the button after it, and reads the verdict line off
the console. It prints the verdict next to the synthetic truth, and the report and replay paths.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from appliance.config import Config, load_config
from appliance.daemon.cli_status import format_status
from appliance.daemon.sim import TruthBounce, sim_world, truth_bounces, write_sim_calibration
from appliance.daemon.status_socket import DaemonNotRunning, request
from drivers.base import monotonic_ns

ROOT = Path(__file__).resolve().parents[1]
PRESS_AFTER_BOUNCE_S = 0.3  # an operator presses a moment after seeing the bounce
VERDICT_LINE = re.compile(r"#(\d+) (?!cancelled)[^\r\n]+")  # what the daemon announces on the console


def _write_config(work: Path, button: str, console_tty: str, epoch_ns: int) -> Path:
    text = (ROOT / "examples" / "demo.toml").read_text()
    for key, value in (("@DIR@", str(work)), ("@BUTTON@", button), ("@CONSOLE@", console_tty),
                       ("@EPOCH@", str(epoch_ns))):
        text = text.replace(key, value)
    path = work / "courtside.toml"
    path.write_text(text)
    return path


def _wait_ready(proc: subprocess.Popen, sock: str, timeout_s: float) -> dict[str, Any]:
    """Until every camera streams and the button box answers."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the daemon exited with {proc.returncode}")
        try:
            st = request(sock, "status")
            if (st["cameras"] and all(c["state"] == "streaming" for c in st["cameras"])
                    and st["button_box"].get("connected")):
                return st
        except DaemonNotRunning:
            pass
        time.sleep(0.2)
    raise RuntimeError("the daemon did not get ready in time")


def _next_bounce(cfg: Config, worlds: dict[str, Any], after_ns: int) -> TruthBounce:
    """The first shot after `after_ns` that some camera sees."""
    for b in truth_bounces(worlds, cfg.cameras[0].sim.world_t0_ns, after_ns, after_ns + int(60e9)):
        if b.seen_by:
            return b
    raise RuntimeError("no visible bounce in the next minute of this rally")


def _wait_event(events: Path, trigger_id: int, kind: str, timeout_s: float) -> dict[str, Any] | None:
    from appliance.outputs.events import read_events

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for ev in read_events(events):
            if ev.get("id") == trigger_id and ev.get("kind") == kind:
                return ev
        time.sleep(0.2)
    return None


def main() -> int:
    from hw_mocks.button_box import VirtualButtonBox
    from hw_mocks.console_pty import ConsolePty

    t_start = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="courtside-demo-"))
    (work / "dev").mkdir()
    box = VirtualButtonBox(work / "dev").start()
    cable = ConsolePty()
    epoch_ns = monotonic_ns()
    cfg_path = _write_config(work, box.path, cable.tty_path, epoch_ns)
    cfg = load_config(cfg_path)
    sock = cfg.daemon.socket
    print(f"courtside demo in {work}")
    print(f"  button box on {box.path}, console on {cable.tty_path}, daemon log {work / 'daemon.log'}")
    # The installer's visit: calibrate each camera at the "court" before the appliance runs.
    worlds = {}
    for cam in cfg.cameras:
        worlds[cam.name] = sim_world(cam)
        cal = write_sim_calibration(cam, cam.calibration, world=worlds[cam.name])
        print(f"  calibrated camera {cam.name} from {len(cal.marks_court_mm)} court marks "
              f"(0.5 px clicks): RMS {cal.rms_px:.2f} px -> {cam.calibration}")
    log = open(work / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "--config", str(cfg_path), "run"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ))
    operator = cable.operator(timeout_s=60)
    try:
        _wait_ready(proc, sock, 40)
        t_streaming = monotonic_ns()
        truth = _next_bounce(cfg, worlds, t_streaming + int((cfg.trigger.before_s + 0.3) * 1e9))
        print(f"daemon ready after {time.monotonic() - t_start:.1f} s; waiting for the next bounce "
              f"({(truth.t_ns - monotonic_ns()) / 1e9:.1f} s)")
        while monotonic_ns() < truth.t_ns + int(PRESS_AFTER_BOUNCE_S * 1e9):
            time.sleep(0.005)
        box.press()
        t_press = time.monotonic()
        print(f"button pressed {PRESS_AFTER_BOUNCE_S:.1f} s after the bounce")
        operator.expect(VERDICT_LINE)
        console_line = operator.match.group(0).strip()
        trigger_id = int(operator.match.group(1))
        print(f"console: {console_line}   ({time.monotonic() - t_press:.1f} s after the press)")
        v = request(sock, "verdict", n=trigger_id)
        for c in v.get("cameras") or []:
            b = c.get("bounce") or {}
            print(f"  camera {c['camera']}: {c.get('frames')} frames, {c.get('verdict')}"
                  + (f" {b['distance_to_line_mm']:+.1f} mm" if b else "")
                  + (f" ({c['reason']})" if c.get("reason") else ""))
        d = v.get("distance_to_line_mm")
        print(f"truth:   {'OUT' if truth.distance_to_line_mm > 0 else 'IN'} {truth.distance_to_line_mm:+.1f} mm "
              f"(bounce at x = {truth.x_mm / 1000:.2f} m along the line)")
        if d is not None:
            lo, hi = v["ci95_mm"]
            print(f"verdict: {v['verdict']} {d:+.1f} mm, 95% {lo:+.1f}..{hi:+.1f} mm, camera {v['camera']}; "
                  f"error {d - truth.distance_to_line_mm:+.1f} mm")
        else:
            print(f"verdict: {v.get('verdict') or v.get('state')} ({v.get('reason') or v.get('error')})")
        print(f"report:  {v.get('report')}")
        replay = _wait_event(Path(cfg.outputs.dir), trigger_id, "replay", 60) if v.get("replay") else None
        print(f"replay:  {replay['path'] if replay else 'not rendered'}"
              + (f" (rendered in {replay['render_ms'] / 1000:.1f} s)" if replay else ""))
        print(f"events:  {Path(cfg.outputs.dir) / 'events.jsonl'}")
        operator.send("status\r")
        operator.expect(r"last verdict:[^\r\n]*")
        print("console `status`:\n  " + "\n  ".join(
            ln for ln in (operator.before + operator.match.group(0)).splitlines()
            if ln.strip() and "status" not in ln[:20]))
        print("`courtside status`:\n" + format_status(request(sock, "status")))
        print(f"demo finished in {time.monotonic() - t_start:.1f} s")
        return 0 if d is not None else 1
    except Exception as exc:  # the demo explains itself; the daemon's log has the details
        print(f"demo failed: {exc} (see {work / 'daemon.log'})")
        return 1
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
        log.close()
        box.stop()
        cable.close()


if __name__ == "__main__":
    raise SystemExit(main())
