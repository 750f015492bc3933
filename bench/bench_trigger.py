"""Button press (pin edge in the firmware simulation) -> TriggerEvent in the host, over a pty.

The firmware runs at real time on the virtual button box in its own process (as on its own chip:
no GIL shared with the host); the bridge reads the pty with pyserial.
Latency = host callback time - the moment the simulated pin changed (CLOCK_MONOTONIC). Also shows
how far the event's t_host_ns (the press time the recording window is centred on) is from the true
edge. Baseline measured in the same run: one TRIGGER frame written on the pty master and read by
pyserial on the slave, no firmware, no bridge — the floor of the transport.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import threading
import time
import tty
from dataclasses import dataclass

import serial

from firmware_bridge import protocol as P
from firmware_bridge.bridge import ButtonBridge, TriggerEvent, monotonic_ns
from hw_mocks.button_box import VirtualButtonBox

TARGET_P99_MS = 10.0


@dataclass
class PressRec:
    sim_ms: int
    scheduled_ns: int
    observed_ns: int


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def raw_pty_baseline(n: int) -> list[float]:
    master, slave = os.openpty()
    tty.setraw(slave)
    ser = serial.Serial(os.ttyname(slave), 115200, timeout=1.0)
    frame = P.encode({"type": P.TRIGGER, "seq": 1, "t_ms": 0})
    lat = []
    try:
        for _ in range(n):
            t0 = monotonic_ns()
            os.write(master, frame)
            got = b""
            while not got.endswith(b"\x00"):
                got += ser.read(max(1, ser.in_waiting))
            lat.append((monotonic_ns() - t0) / 1e6)
            time.sleep(0.002)
    finally:
        ser.close()
        os.close(master)
        os.close(slave)
    return lat


def _box_process(tmp: str, presses: int, paths: "mp.Queue", results: "mp.Queue", go: "mp.Event", done: "mp.Event") -> None:
    with VirtualButtonBox(tmp, speed=1.0, seed=1) as box:
        paths.put(box.path)
        go.wait(15)
        recs = []
        for i in range(presses):
            recs.append(box.press(hold_ms=25, gap_ms=25))
            if i % 50 == 49:  # keep the schedule close to now, as a hand would
                while box.sim.clock.now_ms < recs[-1].sim_ms:
                    time.sleep(0.01)
        deadline = time.monotonic() + 30
        while not box.idle() and time.monotonic() < deadline:
            time.sleep(0.05)
        results.put([(r.sim_ms, r.scheduled_ns, r.observed_ns) for r in recs])
        done.wait(30)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--presses", type=int, default=1000)
    args = ap.parse_args(argv)

    base = raw_pty_baseline(200)
    arrived: dict[int, int] = {}
    events: dict[int, TriggerEvent] = {}
    lock = threading.Lock()

    def on_trigger(ev: TriggerEvent) -> None:
        now = monotonic_ns()
        with lock:
            arrived[ev.t_box_ms] = now
            events[ev.t_box_ms] = ev

    ctx = mp.get_context("fork")
    paths, results, go, done = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Event()
    with tempfile.TemporaryDirectory() as tmp:
        child = ctx.Process(target=_box_process, args=(tmp, args.presses, paths, results, go, done), daemon=True)
        child.start()
        bridge = ButtonBridge(paths.get(timeout=10), on_trigger)
        bridge.start()
        try:
            bridge.wait_connected(3.0)
            time.sleep(1.2)  # a heartbeat or two for the clock offset
            t0 = time.monotonic()
            go.set()
            recs = [PressRec(*r) for r in results.get(timeout=args.presses * 0.2 + 60)]
            deadline = time.monotonic() + 5
            while len(arrived) < len(recs) and time.monotonic() < deadline:
                time.sleep(0.05)
            wall = time.monotonic() - t0
            status = bridge.status()
        finally:
            bridge.stop()
            done.set()
            child.join(timeout=5)

    lat, obs, err = [], [], []
    for rec in recs:
        if rec.sim_ms in arrived:
            lat.append((arrived[rec.sim_ms] - rec.scheduled_ns) / 1e6)
            obs.append((arrived[rec.sim_ms] - rec.observed_ns) / 1e6)
            err.append((events[rec.sim_ms].t_host_ns - rec.scheduled_ns) / 1e6)
    missing = len(recs) - len(lat)
    b50, b99 = pct(base, 50), pct(base, 99)
    p50, p99 = pct(lat, 50), pct(lat, 99)
    print(f"presses: {len(recs)} in {wall:.1f} s, events: {len(lat)}, missing: {missing}, "
          f"corrupt frames: {status.corrupt_frames}")
    print(f"pin edge -> host event:      p50 {p50:6.2f} ms   p99 {p99:6.2f} ms   max {max(lat):6.2f} ms   "
          f"(target p99 < {TARGET_P99_MS:.0f} ms: {'met' if p99 < TARGET_P99_MS else 'MISSED'})")
    print(f"firmware saw edge -> event:  p50 {pct(obs, 50):6.2f} ms   p99 {pct(obs, 99):6.2f} ms")
    print(f"t_host_ns - true edge:       p50 {pct(err, 50):+6.2f} ms   p99 |err| {pct([abs(e) for e in err], 99):6.2f} ms   "
          f"mean {statistics.fmean(err):+.2f} ms")
    print(f"baseline raw pty frame:      p50 {b50:6.3f} ms   p99 {b99:6.3f} ms")
    print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
          "(the simulated box's 1 ms loop wakes late on a loaded machine; a real RP2040 does not)")
    print(f"ratio p50 / baseline p50: {p50 / b50:.1f}x   p99 / baseline p99: {p99 / b99:.1f}x")
    return 0 if missing == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
