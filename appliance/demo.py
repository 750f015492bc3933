"""`make demo`: the appliance on mocked hardware, end to end, the way an operator uses it.

The demo plays the hardware around the daemon: it makes the virtual button box and the console
cable (ptys), calibrates each mock camera from court marks clicked with 0.5 px noise (as an
installer would), starts `courtside run` as a child process (exactly what systemd starts), waits
for a bounce of the synthetic rally, presses the button after it, and reads the verdict line off
the console. It prints the verdict next to the synthetic truth, and the report, replay and footage paths.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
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
                    and (st.get("button_box") or {}).get("connected")):  # None until the bridge is made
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


@dataclass
class SimAppliance:
    """`courtside run` on the demo config with the simulated hardware around it."""

    work: Path
    cfg: Config
    proc: subprocess.Popen
    box: Any  # hw_mocks.button_box.VirtualButtonBox
    cable: Any  # hw_mocks.console_pty.ConsolePty
    operator: Any  # pexpect session on the operator's end of the console cable
    worlds: dict[str, Any]
    log: Any

    @property
    def sock(self) -> str:
        return self.cfg.daemon.socket

    def next_bounce(self, after_ns: int) -> TruthBounce:
        return _next_bounce(self.cfg, self.worlds, after_ns)

    def press_after(self, truth: TruthBounce, delay_s: float = PRESS_AFTER_BOUNCE_S) -> float:
        """Press the button `delay_s` after the bounce; returns time.monotonic() of the press."""
        while monotonic_ns() < truth.t_ns + int(delay_s * 1e9):
            time.sleep(0.002)
        self.box.press()
        return time.monotonic()

    def read_verdict_line(self) -> tuple[int, str]:
        self.operator.expect(VERDICT_LINE)
        return int(self.operator.match.group(1)), self.operator.match.group(0).strip()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()
        self.box.stop()
        self.cable.close()


def launch(work: Path, say: Any = print) -> SimAppliance:
    """Make the hardware, calibrate the cameras, start the daemon; returns once it is ready."""
    from hw_mocks.button_box import VirtualButtonBox
    from hw_mocks.console_pty import ConsolePty

    (work / "dev").mkdir()
    box = VirtualButtonBox(work / "dev").start()
    cable = ConsolePty()
    cfg_path = _write_config(work, box.path, cable.tty_path, 1)
    # The installer's visit: calibrate each camera at the "court" before the appliance runs.
    worlds = {}
    for cam in load_config(cfg_path).cameras:
        worlds[cam.name] = sim_world(cam)
        cal = write_sim_calibration(cam, cam.calibration, world=worlds[cam.name])
        say(f"  calibrated camera {cam.name} from {len(cal.marks_court_mm)} court marks "
            f"(0.5 px clicks): RMS {cal.rms_px:.2f} px -> {cam.calibration}")
    cfg_path = _write_config(work, box.path, cable.tty_path, monotonic_ns())  # the rally starts now
    cfg = load_config(cfg_path)
    log = open(work / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "--config", str(cfg_path), "run"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ))
    app = SimAppliance(work, cfg, proc, box, cable, cable.operator(timeout_s=60), worlds, log)
    try:
        _wait_ready(proc, cfg.daemon.socket, 40)
    except BaseException:
        app.close()
        raise
    return app


def main() -> int:
    t_start = time.monotonic()
    work = Path(tempfile.mkdtemp(prefix="courtside-demo-"))
    print(f"courtside demo in {work} (daemon log {work / 'daemon.log'})")
    try:
        app = launch(work)
    except Exception as exc:  # the demo explains itself; the daemon's log has the details
        print(f"demo failed: {exc} (see {work / 'daemon.log'})")
        return 1
    cfg, sock = app.cfg, app.sock
    print(f"  button box on {app.box.path}, console on {app.cable.tty_path}")
    try:
        truth = app.next_bounce(monotonic_ns() + int((cfg.trigger.before_s + 0.3) * 1e9))
        print(f"daemon ready after {time.monotonic() - t_start:.1f} s; waiting for the next bounce "
              f"({(truth.t_ns - monotonic_ns()) / 1e9:.1f} s)")
        t_press = app.press_after(truth)
        print(f"button pressed {PRESS_AFTER_BOUNCE_S:.1f} s after the bounce")
        trigger_id, console_line = app.read_verdict_line()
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
            by = v.get("called_by") or []
            how = (f"cameras {'+'.join(by)}, " + ("one flight fitted to both" if v.get("joint") else "their calls averaged")
                   if len(by) > 1 else f"camera {v['camera']}")
            print(f"verdict: {v['verdict']} {d:+.1f} mm, 95% {lo:+.1f}..{hi:+.1f} mm, {how}; "
                  f"error {d - truth.distance_to_line_mm:+.1f} mm")
        else:
            print(f"verdict: {v.get('verdict') or v.get('state')} ({v.get('reason') or v.get('error')})")
        print(f"report:  {v.get('report')}")
        replay = _wait_event(Path(cfg.outputs.dir), trigger_id, "replay", 60) if v.get("replay") else None
        print(f"replay:  {replay['path'] if replay else 'not rendered'}"
              + (f" (rendered in {replay['render_ms'] / 1000:.1f} s)" if replay else ""))
        window = _wait_event(Path(cfg.outputs.dir), trigger_id, "window", 10) if cfg.outputs.keep_window else None
        if window is not None:
            print(f"footage: {', '.join(window['clips'].values()) or 'not kept: ' + str(window.get('errors'))}")
            if window.get("measure"):
                print(f"measure it again: {window['measure']}")
        print(f"events:  {Path(cfg.outputs.dir) / 'events.jsonl'}")
        op = app.operator
        op.send("status\r")
        op.expect(r"last verdict:[^\r\n]*")
        print("console `status`:\n  " + "\n  ".join(
            ln for ln in (op.before + op.match.group(0)).splitlines() if ln.strip() and "status" not in ln[:20]))
        print("`courtside status`:\n" + format_status(request(sock, "status")))
        print(f"demo finished in {time.monotonic() - t_start:.1f} s")
        return 0 if d is not None else 1
    except Exception as exc:
        print(f"demo failed: {exc} (see {work / 'daemon.log'})")
        return 1
    finally:
        app.close()


if __name__ == "__main__":
    raise SystemExit(main())
