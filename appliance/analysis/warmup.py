"""A practice run of the measurement before the first trigger.

The first measurement in a fresh analysis process took ~2.2–2.9 s where the later ones take
~1.4 s (bench window, 2 cores): onnxruntime plans its first runs, scipy loads the least-squares
code on its first fit in each worker, and the first large numpy temporaries are page-faulted in.
A referee's first call of the day must not wait for that, so the analysis process measures a
small made-up scene once at start: a lit disc flying over a noisy court at the camera's size,
detected the way a trigger detects it (a frame at a time), looked at again by the centre network
and refined on the fit pool.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from appliance.log import log_event

log = logging.getLogger("courtside.analysis.warmup")

FRAMES = 16
RADIUS_PX = 6.0  # large enough for the light estimate to run on it
STEP_PX = (14.0, 3.0)  # image travel per frame


def practice_scene(width: int, height: int, seed: int = 0) -> tuple[list[np.ndarray], list[tuple[float, float]]]:
    """FRAMES grey frames of a lit disc crossing a noisy, lightly textured court, and its centres."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    court = 90.0 + 6.0 * np.sin(xx / 11.0) + 4.0 * np.cos(yy / 7.0)
    c0 = np.array([width / 2.0 - STEP_PX[0] * FRAMES / 2.0, height / 2.0])
    frames, centres = [], []
    for k in range(FRAMES):
        cu, cv = c0 + k * np.array(STEP_PX)
        x0, x1 = int(max(cu - 2 * RADIUS_PX, 0)), int(min(cu + 2 * RADIUS_PX + 1, width))
        y0, y1 = int(max(cv - 2 * RADIUS_PX, 0)), int(min(cv + 2 * RADIUS_PX + 1, height))
        img = court.copy()
        dx, dy = xx[y0:y1, x0:x1] - cu, yy[y0:y1, x0:x1] - cv
        rho = np.sqrt(dx * dx + dy * dy) / RADIUS_PX
        cover = np.clip((1.0 - rho) * RADIUS_PX + 0.5, 0.0, 1.0)
        lit = 150.0 + 80.0 * np.clip(-dy / RADIUS_PX, -1.0, 1.0)  # brighter on top
        img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1.0 - cover) + lit * cover
        img += rng.normal(0.0, 2.0, img.shape).astype(np.float32)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        centres.append((float(cu), float(cv)))
    return frames, centres


def practice(detector: Any, pool: Any, width: int, height: int, refine: bool = True) -> float:
    """Detect and (with `refine`, as the triggers will) refine the practice scene once; returns the
    milliseconds it took. Anything it raises is logged, never passed on: a practice run that fails
    only leaves the first trigger slow."""
    from appliance.analysis.centre import look_again
    from appliance.analysis.refine import refine_track
    from appliance.analysis.tracker import Track, TrackPoint

    t0 = time.perf_counter()
    try:
        frames, centres = practice_scene(width, height)
        track = Track(points=[TrackPoint(k, k * 20_000_000, u, v, RADIUS_PX * 0.8, 0.9) for k, (u, v) in enumerate(centres)],
                      score=0.9)
        if detector is not None:
            stream = detector.stream()
            for f in frames:
                stream.push(f)
            stream.finish()
            look_again(frames, track.points, getattr(detector, "centre_net", None))  # the centre network's first run
        if refine:
            refine_track(frames, track, 1000.0, pool=pool)
    except Exception as exc:  # the practice must never stop the analysis process from serving
        log_event(log, "practice_failed", logging.WARNING, error=repr(exc))
    ms = (time.perf_counter() - t0) * 1e3
    log_event(log, "practice_done", ms=round(ms, 1))
    return ms
