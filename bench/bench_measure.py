"""Trigger to verdict for a 3 s 720p50 window (150 frames): decode + detect + track + fit, split by
stage, p95 over repeats (target ≤ 1.0 s on the 2-core machine). Baseline in the same run: the
same pipeline with paper 001's 2D fit (begira2d) in place of the ballistic fit.

As in the daemon: the detector works on the frames while they decode (decode and detect overlap,
so their times add up to more than the stage takes), and the track refinement's fits run on the
fit pool's worker processes (one per core). The pool and a practice measurement (warmup.practice)
run before the timed runs, as the daemon's analysis process does when it starts."""

from __future__ import annotations

import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPEATS = 10


def _write_clip(path: Path, seed: int, entropy: str | None = None) -> tuple[object, object]:
    """A 3 s begira window with its bounce 1.5 s in, H.264 exactly as the recorder writes it
    (`entropy` overrides the recorder's default coder)."""
    from appliance.analysis.calibration import calibrate_from_marks, marks_from_json
    from appliance.config import RecordingConfig
    from bench.h264 import write_gray_ts
    from hw_mocks.presets import make_world

    world = make_world("begira", seed, players=1, t_contact_s=2.5)
    cal = calibrate_from_marks(marks_from_json(world.marks(0.5, np.random.default_rng(seed), include_intrinsics=True)))
    t_ns = [int(1.0e9) + i * 20_000_000 for i in range(150)]
    rec = RecordingConfig() if entropy is None else RecordingConfig(entropy=entropy)
    write_gray_ts(path, (world.render(t) for t in t_ns), t_ns, 50.0, 1280, 720, rec)
    return world, cal


def main() -> int:
    logging.disable(logging.INFO)
    from appliance.config import RecordingConfig
    from appliance.analysis.measure import STAGES_AFTER_DETECTION, CourtGeometry, decode_clip, measure_clip, measure_frames
    from appliance.errors import CourtsideError

    try:
        from appliance.analysis.detector import BallDetector

        detector = BallDetector()
    except CourtsideError as exc:
        print(f"bench_measure: skipped: {exc}")
        return 1
    from appliance.analysis.fitpool import shared_pool
    from appliance.analysis.warmup import practice

    pool = shared_pool(0)
    pool.warm_up()
    practice(detector, pool, 1280, 720)  # as the daemon's analysis process does when it starts
    court = CourtGeometry(line_width_mm=50.0, ball_diameter_mm=63.0)
    with tempfile.TemporaryDirectory() as d:
        clip = Path(d) / "window.ts"
        # Time a window the pipeline really measures (bounce found, track refined, fit run): a window
        # it gives up on early would time less work than a trigger costs. Seeds tried are printed.
        for seed in range(7, 17):
            world, cal = _write_clip(clip, seed)
            clip_mb = clip.stat().st_size / 1e6
            exposure_us = float(world.config.exposure_us)
            m, _ = measure_clip(clip, cal, court, method="ballistic", detector=detector, exposure_us=exposure_us, pool=pool)
            if m.bounce is not None:
                break
            print(f"seed {seed}: {m.verdict} ({m.reason}); next seed")
        truth = world.bounces()[0].distance_to_line_mm
        rows = {}
        for method in ("ballistic", "begira2d"):
            runs = []
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                m, _ = measure_clip(clip, cal, court, method=method, detector=detector, exposure_us=exposure_us, pool=pool)
                runs.append(((time.perf_counter() - t0) * 1e3, m))
            rows[method] = runs
        # The baseline: the same window measured as before decode and detection overlapped and
        # the fits had worker processes, from a CABAC recording (the previous default).
        _write_clip(clip, seed, entropy="cabac")
        cabac_mb = clip.stat().st_size / 1e6
        runs = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            timings: dict[str, float] = {}
            frames, t_ns = decode_clip(clip)
            timings["decode"] = (time.perf_counter() - t0) * 1e3
            m = measure_frames(frames, t_ns, cal, court, "ballistic", detector, timings=timings, exposure_us=exposure_us)
            runs.append(((time.perf_counter() - t0) * 1e3, m))
        rows["in turn"] = runs
    print(f"window: begira seed {seed}, 150 frames 1280x720, truth {truth:+.1f} mm from the line; "
          f"recorder defaults (entropy {RecordingConfig().entropy}), {clip_mb:.1f} MB; fit pool {pool.processes} processes")
    print(f"in turn = the baseline: ballistic from a CABAC recording ({cabac_mb:.1f} MB), decode, then detect, then the fits "
          f"in one process")
    for method, runs in rows.items():
        total = np.array([r[0] for r in runs])
        stages = {k: np.median([r[1].timings_ms.get(k, 0.0) for r in runs]) for k in ("decode", "detect") + STAGES_AFTER_DETECTION}
        stages["decode+detect"] = np.median([r[0] - sum(r[1].timings_ms.get(k, 0.0) for k in STAGES_AFTER_DETECTION) for r in runs])
        m = runs[-1][1]
        print(f"{method:10s} trigger-to-verdict 150 frames 720p50: p95 {np.percentile(total, 95):.0f} ms, median {np.median(total):.0f} ms "
              f"({', '.join(f'{k} {v:.0f}' for k, v in stages.items())} ms) -> {m.verdict}"
              + (f" {m.bounce.distance_to_line_mm:+.1f} mm" if m.bounce else f" ({m.reason})"))
    p95 = {k: np.percentile([r[0] for r in v], 95) for k, v in rows.items()}
    print(f"ratio ballistic / begira2d (p95): {p95['ballistic'] / p95['begira2d']:.2f}; "
          f"ballistic / in turn (p95): {p95['ballistic'] / p95['in turn']:.2f}; target <= 1000 ms p95")
    return 0


if __name__ == "__main__":
    sys.exit(main())
