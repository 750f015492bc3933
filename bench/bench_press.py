"""Press to verdict on a 720p50 camera that is recording as the button is pressed.

The daemon's own parts, one camera: a Recorder fed in real time (50 fps, this process, as the
capture and recording run in the daemon) with a begira window's frames, and the analysis process
(analysis_worker.AnalysisWorker, at analysis.nice below the recorder, warmed up as the daemon's
is). The press comes 3 s into the frames; the trigger's window is 3 s before it and 0.5 s after,
so half a second of it is still to be recorded when the press arrives. The time is from the press
to the analysis process's verdict message (what the console then prints).

The analysis decodes and detects what is recorded from the press on, while the rest records
(recording.reader.follow_extract). The baseline, in the same run and alternating with it: the job
handed over only once the window's end is recorded, so the decoding starts after the wait (as the
daemon did before 2026-12-18). Both must make the same call.
"""

from __future__ import annotations

import logging
import queue
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

TRIALS = 4
FPS, BEFORE_S, AFTER_S = 50.0, 3.0, 0.5


def _until(messages: "queue.Queue[dict[str, Any]]", cond: Any, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        msg = messages.get(timeout=max(0.01, deadline - time.monotonic()))
        if cond(msg):
            return msg


def main() -> int:
    logging.disable(logging.WARNING)
    import numpy as np

    from appliance.analysis.calibration import calibrate_from_marks, marks_from_json
    from appliance.config import parse_config
    from appliance.daemon.analysis_worker import AnalysisJob, AnalysisWorker
    from appliance.recording.reader import wait_until_recorded
    from appliance.recording.recorder import Recorder
    from appliance.recording.synthetic import SyntheticFrame
    from drivers.base import monotonic_ns
    from hw_mocks.presets import make_world

    seed = 7  # bench_measure's window: its bounce 1.5 s into the trigger's window
    world = make_world("begira", seed, players=1, t_contact_s=2.5)
    cal = calibrate_from_marks(marks_from_json(world.marks(0.5, np.random.default_rng(seed), include_intrinsics=True)))
    n = int((BEFORE_S + AFTER_S + 0.3) * FPS)
    frames = [world.render(int(1.0e9) + i * 20_000_000) for i in range(n)]
    exposure_us = float(world.config.exposure_us)
    with tempfile.TemporaryDirectory() as d:
        cal.save(Path(d) / "a.json")
        cfg = parse_config({
            "cameras": [{"name": "a", "driver": "mock", "width": 1280, "height": 720, "fps": FPS,
                         "calibration": str(Path(d) / "a.json")}],
            "recording": {"dir": str(Path(d) / "rec"), "min_free_mb": 0},
            "trigger": {"before_s": BEFORE_S, "after_s": AFTER_S},
            "analysis": {"line_moved_mm": 0.0},  # the check after a call comes after the verdict anyway
            "outputs": {"dir": str(Path(d) / "out"), "replay": False, "keep_window": False},
        })
        Path(cfg.outputs.dir).mkdir()
        messages: "queue.Queue[dict[str, Any]]" = queue.Queue()
        worker = AnalysisWorker(cfg, messages.put)
        worker.start()
        try:
            _until(messages, lambda m: m.get("stage") == "calibrations", 120.0)  # warmed up, as at the daemon's start
            got: dict[bool, list[tuple[float, Any]]] = {True: [], False: []}
            split: dict[bool, list[dict[str, float]]] = {True: [], False: []}
            for trial in range(2 * TRIALS):
                follow = trial % 2 == 0  # alternating, so a slow spell of the machine meets both
                rec = Recorder("a", cfg.recording, 1280, 720, FPS)
                rec.start()
                t0 = monotonic_ns() + 50_000_000
                stamps = [t0 + i * 20_000_000 for i in range(n)]

                def feed() -> None:
                    for i, (t, f) in enumerate(zip(stamps, frames)):
                        time.sleep(max(0.0, (t - monotonic_ns()) * 1e-9))
                        rec.submit(SyntheticFrame(f, i, t, exposure_us=exposure_us))

                feeder = threading.Thread(target=feed, daemon=True)
                feeder.start()
                press = t0 + int(BEFORE_S * 1e9)
                time.sleep(max(0.0, (press - monotonic_ns()) * 1e-9))
                job = AnalysisJob(trial + 1, press, "cli", ["a"], BEFORE_S, AFTER_S, cfg.outputs.dir)
                if not follow:
                    wait_until_recorded(cfg.recording.dir, "a", press + int(AFTER_S * 1e9), 10.0)
                worker.submit(job)
                msg = _until(messages, lambda m: m.get("id") == job.id and m.get("stage") in ("measured", "error"), 60.0)
                latency_s = (monotonic_ns() - press) * 1e-9
                result = msg.get("result") or {}
                call = (result.get("verdict"), (result.get("bounce") or {}).get("distance_to_line_mm"))
                got[follow].append((latency_s, call))
                split[follow].append(result.get("timings_ms") or {})
                _until(messages, lambda m: m.get("id") == job.id and m.get("stage") == "done", 60.0)
                feeder.join()
                st = rec.stats()
                rec.close()
                if st.dropped_by_queue:
                    print(f"  trial {trial + 1}: the recorder dropped {st.dropped_by_queue} frames")
        finally:
            worker.stop()
    med = {k: statistics.median(x[0] for x in v) for k, v in got.items()}
    verdicts = {c[0] for v in got.values() for _, c in v}
    mm = [c[1] for v in got.values() for _, c in v if c[1] is not None]
    truth = world.bounces()[0].distance_to_line_mm
    print(f"press -> verdict, one 720p50 camera recording as it is pressed, window {BEFORE_S:g} s + {AFTER_S:g} s, "
          f"{TRIALS} presses each way (begira seed {seed}, truth {truth:+.1f} mm):")
    keys = ("wait_recorded", "extract", "detect", "refine", "fit", "report")
    ways = ((True, "decoding from the press (the daemon)"), (False, "baseline, the job after the window's end"))
    for follow, name in ways:
        lat = [x[0] for x in got[follow]]
        stages = ", ".join(f"{k} {statistics.median(t.get(k, 0.0) for t in split[follow]):.0f}" for k in keys)
        print(f"  {name}: median {med[follow]:.2f} s, max {max(lat):.2f} s ({', '.join(f'{v:.2f}' for v in lat)}); "
              f"analysis ms, median: {stages}")
    # each trial is a fresh recording, and x264's threads do not make the same bitstream twice: the
    # calls agree to a few hundredths of a mm, not to the last digit
    same = len(verdicts) == 1 and len(mm) == 2 * TRIALS and max(mm) - min(mm) < 1.0
    print(f"  ratio decoding from the press / baseline (median): {med[True] / med[False]:.2f}; the same call every "
          f"time: {'yes' if same else 'NO'} ({'/'.join(sorted(map(str, verdicts)))} {min(mm, default=float('nan')):+.2f}"
          f"..{max(mm, default=float('nan')):+.2f} mm)")
    print("  (extract: the decoder's wall time, which includes the wait; wait_recorded: the wait for the window's end "
          "after the decoding of what was there)")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
