"""The clip's light, judged on the small balls of paper 001's set-up (begira: 4-6 px radius)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from appliance.analysis import refine
from appliance.analysis.tracker import Track, TrackPoint
from hw_mocks.presets import make_world
from hw_mocks.render import render_frames


def _light_of_clip(seed: int, flip_up: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """What refine_track estimates on 24 frames around a begira bounce (true centres as the
    track, 0.5 px off; the court's vertical given, as measure gives it, or `flip_up` pointing
    down), and the true light in camera axes."""
    world = make_world("begira", seed, seen_s=0.08)
    cfg, cam = world.config, world.camera
    t_b = world.bounces()[0].t_ns
    t_ns = [t_b + int((k - 12) * 1e9 / cfg.fps) + 7_000_000 for k in range(24)]
    frames, _ = render_frames(world, t_ns)
    rng = np.random.default_rng(seed)
    pts = []
    for i, t in enumerate(t_ns):
        ft = world.frame_truth(t)
        if ft.center_mm is None or not ft.visible or ft.occluded:
            continue
        u, v = cam.silhouette_center_px(np.array([ft.center_mm]), cfg.ball.radius_mm)[0] + rng.normal(0, 0.5, 2)
        pts.append(TrackPoint(i, t, float(u), float(v), float(ft.radius_px) * 0.9, 0.9))
    seen: list[np.ndarray | None] = []
    real = refine.estimate_light

    def spy(*a, **k):
        seen.append(real(*a, **k))
        return seen[-1]

    R = cam.R
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(refine, "estimate_light", spy)
        refine.refine_track(frames, Track(points=pts, score=0.9), cfg.exposure_us, float(cam.K[0, 0]),
                            (float(cam.K[0, 2]), float(cam.K[1, 2])),
                            up_camera=-R[:, 2] if flip_up else R[:, 2])
    L = np.asarray(cfg.light_dir, float)
    return seen[0], R @ (L / np.linalg.norm(L))


def test_the_light_of_begira_clips_is_found() -> None:
    # Judged beside the fits' first-order shading terms the estimate lay a median 96-117° off on
    # such clips, no better than a guess (21° with the court's vertical, 4 of these 6 within 30°);
    # beside an ambient term alone (refine.light_costs), ~10°. On the renders before e0462ea (the
    # court and the shadows drawn up to 0.4 px off) the search took a light from below the court
    # on 2 of 20 clips, which the court's vertical (estimate_light's `up`) ruled out; on the
    # corrected renders all 20 (3001-3020) lie within 16° with or without it.
    angles = []
    for seed in range(3001, 3007):
        got, true = _light_of_clip(seed)
        assert got is not None
        angles.append(math.degrees(math.acos(min(1.0, float(got @ true)))))
    assert float(np.median(angles)) < 15.0 and max(angles) < 25.0, [round(a) for a in angles]


def test_the_courts_vertical_keeps_the_light_above_the_court() -> None:
    # A vertical pointing the other way (a court seen upside down) leaves only lights from below
    # the real court to choose from, whatever the clip shows: the estimate then lies more than
    # 90° from the true light, which shines from above.
    got, true = _light_of_clip(3002, flip_up=True)
    assert got is not None and math.degrees(math.acos(min(1.0, float(got @ true)))) > 90.0
