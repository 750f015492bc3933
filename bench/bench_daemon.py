"""Trigger to verdict through the whole appliance, and the replay clip's render time.

A real `courtside run` on the demo config (its two mock cameras, at the config's size, the virtual button
box and the console on ptys). For each of N shots of the rally: press the button 0.3 s after the
bounce and time press -> the verdict line on the console (what the operator waits for). It
includes the wait for the after_s part of the window to be recorded, by design (the daemon decodes
and detects what is recorded of the window meanwhile).

Baselines measured in the same run, on this machine:
- analysis alone: the same recorded windows extracted and measured in this process (the reader,
  the detector, the fit), without the daemon, its queue, its process hop or the console;
- replay encode alone: as many 1080p frames of one still image through the same x264 settings,
  so the figure shows what the drawing costs over the encoder.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

SHOTS = 6


def _analysis_alone(cfg, t_trigger_ns: int, det) -> float:
    """Seconds to extract and measure every camera's window of one trigger in this process, the
    cameras in turn and the fits in-process, with the daemon's code otherwise (per-frame exposure
    from the index, the call on the bounce before the press)."""
    from appliance.analysis.calibration import load_calibration
    from appliance.analysis.measure import CourtGeometry
    from appliance.daemon.pipeline import _usable_exposures, measure_window
    from appliance.recording.reader import extract

    t0 = time.perf_counter()
    for cam in cfg.cameras:
        frames = extract(cfg.recording.dir, cam.name, t_trigger_ns - int(cfg.trigger.before_s * 1e9),
                         t_trigger_ns + int(cfg.trigger.after_s * 1e9))
        measure_window([f.gray for f in frames], [int(f.record.t_ns) for f in frames],
                       _usable_exposures([float(f.record.exposure_us) for f in frames]),
                       load_calibration(cam.calibration), CourtGeometry.from_config(cfg.court), cfg.analysis.method,
                       det, t_trigger_ns, {})
    return time.perf_counter() - t0


def _encode_alone(n_frames: int, width: int, height: int, fps: float) -> float:
    """Seconds to encode n still frames with the replay's encoder settings."""
    import av

    from appliance.outputs.replay import ReplaySettings

    s = ReplaySettings()
    img = np.full((height, width, 3), 60, np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with av.open(str(Path(tmp) / "still.mp4"), "w") as out:
            st = out.add_stream("libx264", rate=int(round(fps)))
            st.width, st.height, st.pix_fmt = width, height, "yuv420p"
            st.options = {"crf": str(s.crf), "preset": s.preset}
            for _ in range(n_frames):
                out.mux(st.encode(av.VideoFrame.from_ndarray(img, format="bgr24")))
            out.mux(st.encode())
        return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shots", type=int, default=SHOTS)
    ap.add_argument("--keep", action="store_true",
                    help="keep the run's directory (config, daemon.log, ~1 GB of recordings, events) and print it")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="courtside-bench-daemon-"))
    try:
        return _bench(args.shots, work)
    finally:
        if args.keep:
            print(f"run directory kept: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


def _bench(shots: int, work: Path) -> int:
    from appliance.daemon.status_socket import request
    from appliance.demo import PRESS_AFTER_BOUNCE_S, _wait_event, launch
    from drivers.base import monotonic_ns

    app = launch(work, say=lambda *_: None)
    cfg = app.cfg
    lat_s: list[float] = []
    worker_ms: list[float] = []
    triggers: list[int] = []
    replays: list[dict] = []
    try:
        earliest = monotonic_ns() + int((cfg.trigger.before_s + 0.3) * 1e9)
        for _ in range(shots):
            truth = app.next_bounce(earliest)
            t_press = app.press_after(truth)
            trigger_id, line = app.read_verdict_line()
            lat_s.append(time.monotonic() - t_press)
            v = request(app.sock, "verdict", n=trigger_id)
            worker_ms.append(float((v.get("timings_ms") or {}).get("trigger_to_verdict", float("nan"))))
            triggers.append(int(v.get("t_trigger_ns") or truth.t_ns + int(PRESS_AFTER_BOUNCE_S * 1e9)))
            ev = _wait_event(Path(cfg.outputs.dir), trigger_id, "replay", 90) if v.get("replay") else None
            if ev:
                replays.append(ev)
            late_ms = (t_press * 1e9 - truth.t_ns) / 1e6 - PRESS_AFTER_BOUNCE_S * 1e3
            # The next shot still to come: a slow analysis can outlast the shots after this one, and
            # a press on a bounce already past would come seconds late, its bounce outside the window.
            earliest = max(truth.t_ns + int(1e9), monotonic_ns() + int(0.1e9))
            print(f"  #{trigger_id}: {line}  (truth {truth.distance_to_line_mm:+.0f} mm, seen by "
                  f"{'+'.join(truth.seen_by)}; press -> console {lat_s[-1]:.2f} s"
                  + (f"; pressed {late_ms:.0f} ms late" if late_ms > 50 else "") + ")")
        st = request(app.sock, "status")
    finally:
        app.close()
    from appliance.daemon.pipeline import detector_for

    det = detector_for(cfg)  # the daemon's own
    _analysis_alone(cfg, triggers[0], det)  # warm, as the daemon's analysis process is
    alone = [_analysis_alone(cfg, t, det) for t in triggers]
    cams = " and ".join(sorted({f"{c.width}x{c.height}" for c in cfg.cameras}))
    print(f"trigger to verdict (press -> console line), {len(lat_s)} presses, {len(cfg.cameras)} cameras {cams}, window "
          f"{cfg.trigger.before_s:g}+{cfg.trigger.after_s:g} s:")
    print(f"  median {statistics.median(lat_s):.2f} s, max {max(lat_s):.2f} s "
          f"(analysis process: median {statistics.median(worker_ms) / 1000:.2f} s)")
    print(f"  baseline, analysis alone in one process (cameras in turn, fits in-process): median {statistics.median(alone):.2f} s; "
          f"ratio {statistics.median(lat_s) / statistics.median(alone):.2f} "
          f"(the daemon adds what of the after_s wait ({cfg.trigger.after_s:g} s) its decoding does not cover, "
          "the queue and the console)")
    drops = sum(c["frames_dropped"] for c in st["cameras"])
    print(f"  frames dropped by capture meanwhile: {drops}")
    if replays:
        ms = [float(r["render_ms"]) for r in replays]
        frames = int(replays[0].get("frames") or 0)
        w, h, fps = cfg.outputs.replay_width, cfg.outputs.replay_height, cfg.outputs.replay_fps
        print(f"replay clip {w}x{h} {fps:g} fps, {frames} frames: render median {statistics.median(ms) / 1000:.2f} s")
        if frames:
            enc = _encode_alone(frames, w, h, fps)
            print(f"  baseline, encoding {frames} still frames alone: {enc:.2f} s; "
                  f"ratio {statistics.median(ms) / 1000 / enc:.2f}")
    else:
        print("replay clip: none rendered (no verdict with a bounce)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
