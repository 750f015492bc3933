"""The renderer casts the ball's shadow where the camera model and the light put it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hw_mocks.presets import make_world
from hw_mocks.render import render_frames
from hw_mocks.scene import CourtWorld


def _expected_shade(cam, centres: np.ndarray, light: np.ndarray, r_mm: float, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Share of the direct light the ball blocks at each pixel, averaged over the exposure's
    centres: the court points (cam.ground_point, the public camera model) whose ray to the light
    passes within the ball's radius, with the renderer's soft edge."""
    g = cam.ground_point(np.column_stack([xs, ys]))
    ground = np.column_stack([g, np.zeros(len(g))])
    out = np.zeros(len(xs))
    for c in centres:
        rel = c[None] - ground
        along = rel @ light
        perp = np.sqrt(np.maximum(np.einsum("pi,pi->p", rel, rel) - along * along, 0.0))
        out += np.clip((r_mm - perp) / (0.1 * r_mm + 0.03 * c[2]) + 0.5, 0.0, 1.0) * (along > 0)
    return out / len(centres)


@pytest.mark.parametrize("seed, frames_before", [(3001, 0), (3002, 1), (3004, 2)])
def test_the_shadow_is_cast_where_the_light_puts_it(seed: int, frames_before: int) -> None:
    # Two faults put it up to ~0.4 px off: the court's per-pixel rays (cv2.remap's fixed-point
    # interpolation) and the shadow's exposure samples (every k-th of the ball's, not centred on
    # mid-exposure: the shadow lagged the ball).
    world = make_world("begira", seed, seen_s=0.08)
    cfg, cam = world.config, world.camera
    plain = dataclasses.replace(cfg, noise=0.0, players=(), court_texture=0.0, light_variation=0.0)
    t = world.bounces()[0].t_ns - int(frames_before * 1e9 / cfg.fps)
    lit = render_frames(CourtWorld(plain), [t])[0][0].astype(float)
    unshaded = render_frames(CourtWorld(dataclasses.replace(plain, shadows=False)), [t])[0][0].astype(float)
    L = np.asarray(cfg.light_dir, float)
    offs = ((np.arange(8) + 0.5) / 8 - 0.5) * cfg.exposure_us * 1e3  # the exposure's times, ns
    centres = np.array([world.frame_truth(int(t + o)).center_mm for o in offs], float)
    uv = cam.project(centres)
    u0, v0 = uv.mean(axis=0)
    half = 30
    ys, xs = np.mgrid[int(v0) - half:int(v0) + half + 1, int(u0) - half:int(u0) + half + 1]
    xs, ys = xs.ravel(), ys.ravel()
    expected = _expected_shade(cam, centres, L / np.linalg.norm(L), cfg.ball.radius_mm, xs.astype(float), ys.astype(float))
    # What the shadow takes away where the ball is not (without minus with: on a plain court the
    # difference is proportional to the shade, where a ratio would carry the sensor's black level).
    ball = np.hypot(xs - u0, ys - v0) < float(world.frame_truth(t).radius_px) + np.hypot(*(uv[-1] - uv[0])) / 2 + 1.5
    seen = np.maximum(unshaded[ys, xs] - lit[ys, xs], 0.0)
    seen[ball], expected[ball] = 0.0, 0.0
    assert expected.sum() > 2.0  # a shadow outside the ball
    corr = float(np.corrcoef(seen, expected)[0, 1])
    c_seen = np.array([xs @ seen, ys @ seen]) / seen.sum()
    c_expected = np.array([xs @ expected, ys @ expected]) / expected.sum()
    assert corr > 0.99 and np.hypot(*(c_seen - c_expected)) < 0.1, (corr, c_seen - c_expected)
