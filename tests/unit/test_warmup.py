"""The analysis process's practice measurement: the real detector and refinement on a made-up scene."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from appliance.analysis.fitpool import FitPool
from appliance.analysis.warmup import FRAMES, practice, practice_scene


def test_the_practice_scene_is_a_ball_the_detector_and_the_refinement_find():
    from appliance.analysis.detector import BallDetector
    from appliance.analysis.refine import refine_track
    from appliance.analysis.tracker import Track, TrackPoint

    frames, centres = practice_scene(640, 360)
    assert len(frames) == FRAMES and frames[0].shape == (360, 640) and frames[0].dtype == np.uint8
    dets = BallDetector().detect(frames)
    found = [min((np.hypot(d.u - u, d.v - v) for d in row), default=np.inf) for row, (u, v) in zip(dets, centres)]
    assert sum(f < 2.0 for f in found) >= FRAMES - 4  # a real ball to the detector, not noise
    track = Track([TrackPoint(k, k * 20_000_000, u + 0.7, v - 0.6, 4.8, 0.9) for k, (u, v) in enumerate(centres)], 0.9)
    refined = refine_track(frames, track, 1000.0)
    moved = [np.hypot(p.u - q.u, p.v - q.v) for p, q in zip(refined.points, track.points)]
    assert np.median(moved) > 0.3  # the fits ran and pulled the offset starts in


def test_practice_runs_on_the_pool_and_never_raises(caplog):
    class Broken:
        def stream(self):
            raise RuntimeError("model went away")

    pool = FitPool(2)
    calls = []
    run = pool.map
    pool.map = lambda fn, items: (calls.append(fn), run(fn, items))[1]  # type: ignore[method-assign]
    try:
        with caplog.at_level(logging.WARNING):
            assert practice(Broken(), pool, 320, 180) >= 0.0
        failed = [r for r in caplog.records if r.getMessage() == "practice_failed"]
        assert failed and "model went away" in failed[0].error
        from appliance.analysis.detector import BallDetector

        assert practice(BallDetector(), pool, 320, 180) > 0.0
        assert calls  # the refinement's fits went to the pool
    finally:
        pool.close()


@pytest.mark.parametrize("size", [(64, 64), (1920, 1080)])
def test_practice_scene_fits_any_camera_size(size):
    frames, _ = practice_scene(*size)
    assert frames[0].shape == (size[1], size[0])
