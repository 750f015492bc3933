"""`courtside record --config FILE`: capture and recording alone (the daemon embeds the same parts)."""

from __future__ import annotations

import argparse
import signal
import threading
import time

from appliance.errors import CourtsideError
from appliance.recording.recorder import Recorder
from appliance.recording.service import CameraRecording
from appliance.units import parse_duration_s

REOPEN_EVERY_S = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=argparse.SUPPRESS, help="configuration file")
    parser.add_argument("--camera", action="append", help="record only this camera (repeatable; default all)")
    parser.add_argument("--duration", help="stop after this long (e.g. 30s, 10min); default: until SIGINT/SIGTERM")
    parser.add_argument("--stats-every", default="5s", help="print a status line this often (default 5s, 0 = never)")


def _open(cam_cfg: object, frames_held: int):  # -> drivers.base.Camera, started
    from drivers.factory import open_camera

    # The recorder's queue holds up to frames_held frames; Aravis frames are views into a pooled
    # buffer, so the pool must be larger than that or the camera starves.
    cam = open_camera(cam_cfg, frames_held=frames_held)
    cam.start()
    return cam


def _line(svc: CameraRecording) -> str:
    s = svc.stats()
    r = s.recorder
    return (f"{r.camera}: written={r.frames_written} queue={r.queue_depth}/{r.queue_capacity} "
            f"lag={r.encoder_lag_ms:.0f}ms dropped_queue={r.dropped_by_queue} dropped_disk={r.dropped_disk_full} "
            f"disk_full={'yes' if r.disk_full else 'no'} free={r.disk_free_bytes // 2**20}MiB "
            f"camera={'LOST' if s.camera_lost else 'ok'} segment={r.segment_path}")


def run(args: argparse.Namespace) -> int:
    from appliance.cli import DEFAULT_CONFIG
    from appliance.config import load_config

    cfg = load_config(getattr(args, "config", None) or DEFAULT_CONFIG)
    cams = [cfg.camera(n) for n in args.camera] if args.camera else list(cfg.cameras)
    if not cams:
        raise CourtsideError("no cameras configured", hint="add a [[cameras]] section to the config")
    duration_s = parse_duration_s(args.duration) if args.duration else None
    every_s = parse_duration_s(args.stats_every)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    services: list[tuple[object, CameraRecording]] = []
    try:
        for cc in cams:
            rec = Recorder(cc.name, cfg.recording, cc.width, cc.height, cc.fps)
            rec.start()  # directory problems surface before any camera is touched
            try:
                cam = _open(cc, cfg.recording.queue_frames)
            except BaseException:
                rec.close()
                raise
            svc = CameraRecording(cam, rec)
            svc.start()
            services.append((cc, svc))
            print(f"recording {cc.name} ({cc.width}x{cc.height}@{cc.fps:g}) into {rec.cam_dir}", flush=True)
        t_end = time.monotonic() + duration_s if duration_s else None
        next_line = time.monotonic() + every_s
        last_try: dict[str, float] = {}
        while not stop.wait(0.2):
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            for cc, svc in services:
                if not svc.alive and now - last_try.get(cc.name, 0.0) >= REOPEN_EVERY_S:
                    last_try[cc.name] = now
                    try:
                        _close_camera(svc.camera)
                        svc.swap_camera(_open(cc, cfg.recording.queue_frames))
                        print(f"{cc.name}: camera back", flush=True)
                    except CourtsideError as exc:
                        print(f"{cc.name}: camera still unavailable: {exc}", flush=True)
            if every_s > 0 and now >= next_line:
                next_line = now + every_s
                for _, svc in services:
                    print(_line(svc), flush=True)
    finally:
        for _, svc in services:
            svc.stop()
            _close_camera(svc.camera)
    for _, svc in services:
        print("final " + _line(svc), flush=True)
    return 0


def _close_camera(cam: object) -> None:
    for step in ("stop", "close"):
        try:
            getattr(cam, step)()
        except Exception:
            pass
