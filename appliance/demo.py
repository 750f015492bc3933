"""`make demo`: the daemon with examples/demo.toml on mocked hardware, one trigger, the verdict.

Runs `courtside run` as a child process (exactly what systemd starts), waits until the camera
streams, triggers over the daemon socket, and prints the verdict with its report and replay paths.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from appliance.daemon.cli_status import format_status
from appliance.daemon.status_socket import DaemonNotRunning, request

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    work = Path(tempfile.mkdtemp(prefix="courtside-demo-"))
    cfg = work / "courtside.toml"
    cfg.write_text((ROOT / "examples" / "demo.toml").read_text().replace("@DIR@", str(work)))
    sock = str(work / "courtside.sock")
    log = open(work / "daemon.log", "w")
    print(f"courtside demo in {work} (daemon log: {work / 'daemon.log'})")
    proc = subprocess.Popen([sys.executable, "-m", "appliance.cli", "--config", str(cfg), "run"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ))
    try:
        deadline = time.monotonic() + 30
        st = None
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                print(f"daemon exited with {proc.returncode}; see {work / 'daemon.log'}")
                return 1
            try:
                st = request(sock, "status")
                if st["cameras"] and all(c["state"] == "streaming" for c in st["cameras"]):
                    break
            except DaemonNotRunning:
                pass
            time.sleep(0.3)
        time.sleep(4.0)  # record a few seconds: the window is 3 s before the press
        st = request(sock, "status")
        print(format_status(st))
        res = request(sock, "trigger", source="demo")
        print(f"button pressed: trigger #{res['id']}")
        v = None
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            v = request(sock, "verdict", n=res["id"])
            if v and v.get("state") in ("done", "failed"):
                break
            time.sleep(0.3)
        if not v or v.get("state") != "done":
            print(f"no verdict: {v}")
            return 1
        cams = v.get("cameras") or []
        for c in cams:
            print(f"camera {c['camera']}: recorded and extracted {c.get('frames')} frames; {c.get('verdict')}"
                  + (f" ({c['reason']})" if c.get("reason") else ""))
        d = v.get("distance_to_line_mm")
        if d is not None:
            print(f"verdict: {v['verdict']}  distance {d:+.1f} mm  95% {v['ci95_mm'][0]:+.1f}..{v['ci95_mm'][1]:+.1f} mm")
        for key in ("report", "replay"):
            if v.get(key):
                print(f"{key}: {v[key]}")
        print(f"events: {work / 'events' / 'events.jsonl'}")
        return 0
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


if __name__ == "__main__":
    raise SystemExit(main())
