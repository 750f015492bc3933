"""Synthetic bounce observations for the measurement tests: a posed camera, court marks with
click noise, and ballistic flights through a chosen contact, projected with pixel noise."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from appliance.analysis.bounce import GRAVITY, Observations
from appliance.analysis.calibration import Calibration, Marks, calibrate_from_marks, pose_look_at

W, H = 1280, 720
K_TRUE = np.array([[1100.0, 0, 639.5], [0, 1100.0, 359.5], [0, 0, 1.0]])
DIST_TRUE = np.array([-0.05, 0.02, 0, 0, 0])
BALL_R = 31.5


def true_camera(eye: tuple[float, float, float] = (-1500.0, 2500.0, 3000.0)) -> Calibration:
    rv, tv = pose_look_at(list(eye), [4500.0, 0.0, 0.0])
    return Calibration(K_TRUE, DIST_TRUE, rv, tv, (W, H), 0.0, 0.0)


OTHER_END = (10500.0, 2300.0, 3200.0)  # a second camera at the far end of the stretch, looking back


def court_marks(cam: Calibration, rng: np.random.Generator, noise_px: float = 0.5) -> Marks:
    xs, ys = np.meshgrid(np.arange(0.0, 9001.0, 750.0), [-2000.0, -1000.0, -50.0, 0.0, 1000.0, 2000.0])
    court = np.column_stack([xs.ravel(), ys.ravel()])
    uv = cam.project(np.column_stack([court, np.zeros(len(court))]))
    ok = (uv[:, 0] > 2) & (uv[:, 0] < W - 3) & (uv[:, 1] > 2) & (uv[:, 1] < H - 3)
    return Marks((W, H), court[ok], uv[ok] + rng.normal(0.0, noise_px, (int(ok.sum()), 2)))


def calibrated(rng: np.random.Generator, eye: tuple[float, float, float] | None = None) -> Calibration:
    return calibrate_from_marks(court_marks(true_camera() if eye is None else true_camera(eye), rng))


@dataclass
class Shot:
    x_mm: float
    y_mm: float
    v_in: np.ndarray
    v_out: np.ndarray


def centres(shot: Shot, t_s: np.ndarray, land_again: bool = False) -> np.ndarray:
    """Ball centres at t_s from the contact. `land_again`: the outgoing arc comes down on the
    court a second time (and leaves it at 0.9x along, 0.6x up) instead of passing through it."""
    c = np.array([shot.x_mm, shot.y_mm, BALL_R])
    v = np.where((t_s < 0)[:, None], shot.v_in, shot.v_out)
    X = c + v * t_s[:, None] + 0.5 * GRAVITY * (t_s**2)[:, None]
    t2 = 2.0 * shot.v_out[2] / -GRAVITY[2]
    after = t_s > t2
    if land_again and np.any(after):
        c2 = c + shot.v_out * t2 + 0.5 * GRAVITY * t2**2
        v3 = (shot.v_out + GRAVITY * t2) * np.array([0.9, 0.9, -0.6])
        d = t_s[after] - t2
        X[after] = c2 + v3 * d[:, None] + 0.5 * GRAVITY * (d**2)[:, None]
    return X


def silhouette_px(cam: Calibration, X: np.ndarray) -> np.ndarray:
    """Distorted pixel of the sphere outline's centre (what a good detector reports)."""
    pc = X @ cam.R.T + cam.tvec
    s = pc[:, 2] / (pc[:, 2] ** 2 - BALL_R**2)
    n = np.column_stack([pc[:, 0] * s, pc[:, 1] * s, np.ones(len(pc))])
    return cv2.projectPoints(n, np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 2)


def random_shot(rng: np.random.Generator) -> Shot:
    ang = rng.uniform(0, 2 * np.pi)
    speed = rng.uniform(6000.0, 18000.0)
    v_in = np.array([speed * np.cos(ang), speed * np.sin(ang), -rng.uniform(3000.0, 7000.0)])
    return Shot(rng.uniform(1500.0, 8500.0), rng.uniform(-200.0, 200.0), v_in, v_in * np.array([0.8, 0.8, -0.6]))


def observe(shot: Shot, rng: np.random.Generator, noise_px: float = 0.3, n_side: int = 12, fps: float = 50.0,
            t0_ns: int = 5_000_000_000, drop: tuple[int, ...] = (), eye: tuple[float, float, float] | None = None,
            clock_offset_ns: int = 0, n_after: int | None = None, land_again: bool = False) -> Observations:
    """`eye`: the camera's position (default true_camera's); `clock_offset_ns`: added to the frame
    times the camera reports (a camera whose clock runs ahead); `n_after`: frames after the contact
    (default n_side); `land_again`: see centres."""
    cam = true_camera() if eye is None else true_camera(eye)
    idx = np.arange(-n_side, n_side if n_after is None else n_after)
    t_s = (idx + rng.uniform(0.05, 0.95)) / fps
    X = centres(shot, t_s, land_again)
    uv = silhouette_px(cam, X) + rng.normal(0.0, noise_px, (len(t_s), 2))
    keep = np.array([i not in drop for i in range(len(idx))])
    frames = idx - idx[0]
    r = cam.K[0, 0] * BALL_R / np.linalg.norm(X @ cam.R.T + cam.tvec, axis=1)
    return Observations(frames[keep], (t0_ns + clock_offset_ns + np.round(t_s * 1e9)).astype(np.int64)[keep], uv[keep], r[keep])
