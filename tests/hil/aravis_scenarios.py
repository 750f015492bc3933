"""Aravis hardware-in-the-loop scenarios; run INSIDE a private network namespace.

    unshare -n -- sh -c 'ip link set lo up && exec .venv/bin/python tests/hil/aravis_scenarios.py all'

Each scenario starts its own `arv-fake-gv-camera-0.8` on 127.0.0.1, drives it through the real
AravisCamera and records what happened; the result is one JSON object on stdout that
tests/hil/test_aravis.py asserts on. Nothing here asserts: it only measures.
"""

from __future__ import annotations

import json
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.aravis import AravisCamera  # noqa: E402
from drivers.base import CameraLost, ControlOutOfRange, FrameTimeout  # noqa: E402
from hw_mocks.aravis_fake import FakeGvCamera  # noqa: E402

ADDRESS = "127.0.0.1"


def _camera(**kw: Any) -> AravisCamera:
    # A 10 s heartbeat timeout: a CI host that stalled for over the fake's own 3 s made it drop us
    # (control-lost) once, 2026-12-17; the scenarios test other things than the heartbeat.
    base = dict(address=ADDRESS, name="fake", width=320, height=240, fps=50.0, exposure_us=2000.0,
                heartbeat_timeout_ms=10_000)
    base.update(kw)
    return AravisCamera(**base)


def controls() -> dict[str, Any]:
    out: dict[str, Any] = {}
    with FakeGvCamera(ADDRESS):
        own = _camera(heartbeat_timeout_ms=0)  # 0 leaves the camera's own timeout as it is
        own.open()
        out["own_heartbeat_timeout_ms"] = own.stats().extra.get("heartbeat_timeout_ms")
        own.close()
        cam = _camera(gain_db=4.0)
        cam.open()
        try:
            c = cam.controls
            out["initial"] = c.snapshot()
            out["set"] = {"exposure_us": c.set("exposure_us", 2000.0), "gain_db": c.set("gain_db", 6.0),
                          "frame_rate_hz": c.set("frame_rate_hz", 50.0)}
            out["readback"] = c.snapshot()
            g = c.bounds("gain_db")
            e = c.bounds("exposure_us")
            out["gain_bounds"] = [g.minimum, g.maximum, g.step, g.unit]
            out["exposure_bounds"] = [e.minimum, e.maximum, e.unit]
            try:
                c.set("exposure_us", e.maximum * 10)
                out["out_of_range"] = None
            except ControlOutOfRange as exc:
                out["out_of_range"] = {"hint": exc.hint, "min": exc.allowed.minimum, "max": exc.allowed.maximum}
            # A control change from another thread while streaming runs on the capture thread.
            cam.start()
            before = cam.read(2.0)
            result: dict[str, Any] = {}
            setter = threading.Thread(target=lambda: result.update(v=cam.controls.set("exposure_us", 3000.0)))
            setter.start()
            frames_after = []
            for _ in range(10):
                frames_after.append(cam.read(2.0).exposure_us)
            setter.join(5)
            out["threaded_set"] = {"returned": result.get("v"), "before": before.exposure_us,
                                   "last_frame": frames_after[-1], "device": cam.controls.get("exposure_us")}
            out["info"] = {"model": cam.info().model, "width": cam.info().width, "height": cam.info().height,
                           "pixel_format": cam.info().pixel_format, "packet_size": cam.stats().extra.get("packet_size"),
                           "heartbeat_timeout_ms": cam.stats().extra.get("heartbeat_timeout_ms")}
        finally:
            cam.close()
    return out


def acquire(n: int = 120) -> dict[str, Any]:
    with FakeGvCamera(ADDRESS):
        cam = _camera()
        cam.open()
        cam.start()
        seqs, ts, px, shapes = [], [], [], set()
        t_wall = time.monotonic()
        arrival_lag = []
        for _ in range(n):
            f = cam.read(2.0)
            seqs.append(f.seq)
            ts.append(f.t_ns)
            px.append(int(f.gray[0, 0]))
            shapes.add(f.gray.shape)
            arrival_lag.append(time.clock_gettime_ns(time.CLOCK_MONOTONIC) - f.t_ns)
        wall_s = time.monotonic() - t_wall
        stats = cam.stats()
        # Frames a consumer keeps must not be overwritten while it holds them.
        kept = [cam.read(2.0) for _ in range(4)]
        copies = [f.data.copy() for f in kept]
        for _ in range(30):
            last = cam.read(2.0)
        held_intact = all(np.array_equal(f.data, c) for f, c in zip(kept, copies))
        later_changed = any(not np.array_equal(last.data, c) for c in copies)
        del kept, last
        cam.stop()
        # stop/start again reuses the same pooled buffers
        cam.start()
        again = [cam.read(2.0).seq for _ in range(5)]
        cam.close()
    return {"seqs": seqs, "t_ns": ts, "px": px, "shapes": [list(s) for s in shapes], "wall_s": wall_s,
            "delivered": stats.frames_delivered, "dropped": stats.frames_dropped, "fps": stats.fps,
            "extra": stats.extra, "again": again, "lag_ns": arrival_lag,
            "held_intact": held_intact, "later_changed": later_changed}


def lossy(seconds: float = 3.0, per_thousand: int = 50, packet_resend: bool = False) -> dict[str, Any]:
    """5 % of packets lost: at 160x120 a frame is 14 packets, so about half arrive whole."""
    errors: list[str] = []
    seqs: list[int] = []
    with FakeGvCamera(ADDRESS, lost_per_thousand=per_thousand):
        cam = _camera(width=160, height=120, packet_resend=packet_resend)
        cam.open()
        cam.start()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                seqs.append(cam.read(1.0).seq)
            except FrameTimeout as exc:
                errors.append(str(exc))
        cam.stop()  # stop() takes a last copy of the stream counters
        stats = cam.stats()
        cam.close()
    return {"seqs": seqs, "delivered": stats.frames_delivered, "dropped": stats.frames_dropped,
            "last_seq": stats.last_seq, "extra": stats.extra, "timeouts": errors, "seconds": seconds}


def lost_and_back() -> dict[str, Any]:
    out: dict[str, Any] = {}
    fake = FakeGvCamera(ADDRESS)
    fake.start()
    cam = _camera()
    cam.open()
    cam.start()
    out["before"] = [cam.read(2.0).seq for _ in range(10)]
    t_kill = time.monotonic()
    fake.kill()
    reads_ok = 0
    try:
        while time.monotonic() - t_kill < 10:
            cam.read(1.0)
            reads_ok += 1  # frames already in flight
    except CameraLost as exc:
        out["lost_after_s"] = time.monotonic() - t_kill
        out["lost_message"] = str(exc)
    except FrameTimeout:
        out["lost_after_s"] = None
    out["reads_after_kill"] = reads_ok
    try:
        cam.read(0.5)
        out["still_lost"] = False
    except CameraLost:
        out["still_lost"] = True
    t0 = time.monotonic()
    cam.close()  # the dead session's teardown must not block the caller
    out["close_after_lost_s"] = time.monotonic() - t0
    t0 = time.monotonic()
    try:
        cam.reconnect(timeout_s=0.3)
        out["reconnect_while_dead"] = "reconnected?!"
    except Exception as exc:  # noqa: BLE001 - we record what it raised
        out["reconnect_while_dead"] = type(exc).__name__
    out["reconnect_while_dead_s"] = time.monotonic() - t0
    fake.start()
    t0 = time.monotonic()
    cam.reconnect(timeout_s=5.0)
    out["reconnect_s"] = time.monotonic() - t0
    after = [(f.seq, f.t_ns) for f in (cam.read(2.0) for _ in range(20))]
    out["after"] = [seq for seq, _ in after]
    out["after_t_ns"] = [t for _, t in after]
    out["stats_after"] = {"delivered": cam.stats().frames_delivered, "errors": cam.stats().errors}
    cam.close()
    fake.stop()
    return out


def software_trigger() -> dict[str, Any]:
    out: dict[str, Any] = {}
    with FakeGvCamera(ADDRESS):
        cam = _camera(trigger_mode="software")
        cam.open()
        cam.start()
        try:
            cam.read(0.4)
            out["untriggered"] = "frame"
        except FrameTimeout:
            out["untriggered"] = "timeout"
        seqs = []
        for _ in range(3):
            cam.trigger()
            seqs.append(cam.read(2.0).seq)
        try:
            cam.read(0.3)
            out["after"] = "frame"
        except FrameTimeout:
            out["after"] = "timeout"
        out["seqs"] = seqs
        out["extra_trigger_mode"] = cam.stats().extra.get("trigger_mode")
        cam.close()
    return out


SCENARIOS: dict[str, Callable[[], dict[str, Any]]] = {
    "controls": controls,
    "acquire": acquire,
    "lossy": lossy,
    "lossy_resend": lambda: lossy(seconds=2.0, packet_resend=True),
    "software_trigger": software_trigger,
    "lost_and_back": lost_and_back,
}


def main(names: list[str]) -> int:
    if names == ["all"]:
        names = list(SCENARIOS)
    results: dict[str, Any] = {}
    for name in names:
        t0 = time.monotonic()
        try:
            results[name] = SCENARIOS[name]()
        except Exception:  # noqa: BLE001 - reported to the test, which fails with the traceback
            results[name] = {"exception": traceback.format_exc()}
        results[name]["scenario_s"] = time.monotonic() - t0
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or ["all"]))
