"""Paper 001's 2D bounce method (the Begira system), kept as the benchmark's baseline.

Split the track where the velocity vector's angle changes most (its modulus breaks ties), fit a
least-squares curve to each side with eq. 10's rejection (drop points whose residual exceeds the
mean), intersect the two curves, move from the ball centre to the touch point by the image radius
(eqs. 11–12), map it to the court with the homography (eq. 7) and shift it along the viewing
direction to the point under the centre (eqs. 13–14). Its interval is a Monte Carlo over the
centres' residual scatter (the paper has none).
"""

from __future__ import annotations

import math

import numpy as np

from appliance.analysis.bounce import Z95, BounceError, BounceFit, Observations
from appliance.analysis.calibration import Calibration


# Points fitted on each side of the split. The image of a ballistic arc is far from a polynomial
# over a long stretch (perspective, the ball flying towards or away from the camera); paper 001
# relies on the track being "quasi linear close to the bounce point", and in the accuracy bench 5
# points a side give its best figures (4: noisier, 8 or 12: biased by the curve model).
WINDOW_FRAMES = 5


def split_by_velocity_angle(uv: np.ndarray, t_s: np.ndarray, lo: int = 0, hi: int | None = None) -> int:
    """Index of the last point before the bounce: the largest change of velocity angle."""
    v = np.diff(uv, axis=0) / np.diff(t_s)[:, None]
    ang = np.arctan2(v[:, 1], v[:, 0])
    mod = np.hypot(v[:, 0], v[:, 1])
    dang = np.abs((np.diff(ang) + np.pi) % (2 * np.pi) - np.pi)
    dmod = np.abs(np.diff(mod)) / (np.maximum(mod[:-1], 1e-9))
    hi = len(dang) if hi is None else min(hi, len(dang))
    lo = max(lo, 0)
    if hi <= lo:
        raise BounceError("too few points to split the track", reason="too_few_points")
    seg = slice(lo, hi)
    # Similar angles: the modulus breaks the deadlock (score = angle, tie-broken by modulus).
    score = dang[seg] + 1e-3 * dmod[seg]
    return lo + int(np.argmax(score)) + 1  # velocity j spans points j, j+1


def _fit_side(t: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Quadratic u(t), v(t) with eq. 10's rejection; returns (2, 3) polynomial coefficients."""
    deg = 2 if len(t) >= 4 else 1
    coef = np.array([np.polyfit(t, uv[:, i], deg) for i in range(2)])
    res = np.hypot(*(np.array([np.polyval(c, t) for c in coef]) - uv.T))
    keep = res <= res.mean()
    if keep.sum() >= deg + 2:
        coef = np.array([np.polyfit(t[keep], uv[keep, i], deg) for i in range(2)])
    if deg == 1:
        coef = np.column_stack([np.zeros(2), coef])
    return coef


def _intersect(c1: np.ndarray, c2: np.ndarray, t_guess: float) -> np.ndarray:
    """Point where curve 1 (at t1) meets curve 2 (at t2): Gauss-Newton on c1(t1) − c2(t2)."""
    t1 = t2 = t_guess
    for _ in range(30):
        r = np.array([np.polyval(c1[i], t1) - np.polyval(c2[i], t2) for i in range(2)])
        J = np.array([[np.polyval(np.polyder(c1[i]), t1), -np.polyval(np.polyder(c2[i]), t2)] for i in range(2)])
        try:
            step = np.linalg.lstsq(J, -r, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        step = np.clip(step, -0.02, 0.02)
        t1, t2 = t1 + step[0], t2 + step[1]
        if np.max(np.abs(step)) < 1e-9:
            break
    p1 = np.array([np.polyval(c1[i], t1) for i in range(2)])
    p2 = np.array([np.polyval(c2[i], t2) for i in range(2)])
    return np.concatenate([0.5 * (p1 + p2), [0.5 * (t1 + t2)]])


def _touch_px(cal: Calibration, center_px: np.ndarray, radius_px: float, ball_radius_mm: float) -> np.ndarray:
    """Eqs. 11–12: the touch point, below the centre by the image radius in the image's "down"
    direction at the ball (alpha), which the calibrated camera gives."""
    X = np.append(cal.image_to_court(center_px[None, :], z_mm=ball_radius_mm)[0], ball_radius_mm)
    ends = cal.project(np.array([X, X - [0.0, 0.0, ball_radius_mm]]))
    down = ends[1] - ends[0]
    down /= max(np.linalg.norm(down), 1e-9)
    if radius_px <= 0:
        radius_px = float(np.linalg.norm(ends[1] - ends[0]))
    return center_px + radius_px * down


def _contact_from_center_px(cal: Calibration, center_px: np.ndarray, radius_px: float, ball_radius_mm: float) -> np.ndarray:
    """Eqs. 11–14: touch point below the centre by the image radius, homography to the court, then
    the shift v(R, t) along the camera's viewing direction to the point under the centre.

    The touch pixel's ray meets the court in front of the contact; the shift is what the
    calibrated camera predicts for a ball standing at the current estimate (a sphere's outline
    seen from this pose), iterated to a fixed point so that it holds at the contact itself."""
    g = cal.image_to_court(_touch_px(cal, center_px, radius_px, ball_radius_mm)[None, :], z_mm=0.0)[0]
    c = g.copy()
    for _ in range(4):
        X = np.array([[c[0], c[1], ball_radius_mm]])
        centre_model = _silhouette_center(cal, X, ball_radius_mm)
        r_model = _silhouette_radius(cal, X, ball_radius_mm)
        g_model = cal.image_to_court(_touch_px(cal, centre_model, r_model, ball_radius_mm)[None, :], z_mm=0.0)[0]
        c = g + (c - g_model)
    return c


def _silhouette_center(cal: Calibration, X: np.ndarray, r_mm: float) -> np.ndarray:
    """Undistorted pixel of the centre of a sphere's outline (not the projected centre)."""
    pc = (cal.R @ X.reshape(3) + np.asarray(cal.tvec, float).reshape(3))
    s = pc[2] / (pc[2] ** 2 - r_mm**2)
    K = cal.K
    return np.array([K[0, 0] * pc[0] * s + K[0, 2], K[1, 1] * pc[1] * s + K[1, 2]])


def _silhouette_radius(cal: Calibration, X: np.ndarray, r_mm: float) -> float:
    pc = (cal.R @ X.reshape(3) + np.asarray(cal.tvec, float).reshape(3))
    d = float(np.linalg.norm(pc))
    return float(cal.K[0, 0] * r_mm / np.sqrt(max(d * d - r_mm * r_mm, 1e-9)))


def _split_cost(t_s: np.ndarray, uv: np.ndarray, k: int, window: int) -> float:
    lo, hi = max(0, k - window + 1), min(len(t_s), k + window + 1)
    if k + 1 - lo < 3 or hi - (k + 1) < 3:
        return float("inf")
    cost = 0.0
    for a, b in ((lo, k + 1), (k + 1, hi)):
        for i in range(2):
            c = np.polyfit(t_s[a:b], uv[a:b, i], 2 if b - a >= 4 else 1)
            cost += float(np.sum((np.polyval(c, t_s[a:b]) - uv[a:b, i]) ** 2))
    return cost


def begira_fit(
    obs: Observations,
    cal: Calibration,
    ball_radius_mm: float,
    split_index: int | None = None,
    window_frames: int = WINDOW_FRAMES,
    mc_draws: int = 40,
    seed: int = 0,
) -> BounceFit:
    n = len(obs)
    if n < 6:
        raise BounceError(f"only {n} ball positions; the 2D method needs 6", reason="too_few_points")
    t0 = int(obs.t_ns[0])
    t_s = (obs.t_ns - t0).astype(float) * 1e-9
    uv = cal.undistort_px(obs.uv)  # the paper undistorts the frames first
    if split_index is None:
        j = split_by_velocity_angle(uv, t_s)
    else:
        j = split_by_velocity_angle(uv, t_s, split_index - 2, split_index + 2)
    # The vertex of the largest turn belongs to one side or the other: keep the better fit.
    k = min((j - 1, j), key=lambda kk: _split_cost(t_s, uv, kk, window_frames))
    lo, hi = max(0, k - window_frames + 1), min(n, k + window_frames + 1)
    if k + 1 - lo < 3 or hi - (k + 1) < 3:
        raise BounceError("the ball is not seen on both sides of the bounce", reason="ball_not_seen_at_bounce")
    ts, us = t_s[lo:hi], uv[lo:hi]
    kk = k + 1 - lo
    radius = float(np.median(obs.radius_px[max(lo, k - 2) : k + 3])) if np.any(obs.radius_px > 0) else 0.0
    t_guess = 0.5 * (t_s[k] + t_s[k + 1])

    def solve(u: np.ndarray) -> tuple[np.ndarray, float]:
        c1, c2 = _fit_side(ts[:kk], u[:kk]), _fit_side(ts[kk:], u[kk:])
        hit = _intersect(c1, c2, t_guess)
        # Distortion already removed: map through a distortion-free copy of the calibration.
        und = Calibration(cal.K, np.zeros(5), cal.rvec, cal.tvec, cal.image_size, cal.rms_px, cal.rms_mm)
        return _contact_from_center_px(und, hit[:2], radius, ball_radius_mm), float(hit[2])

    xy, tc = solve(us)
    c1, c2 = _fit_side(ts[:kk], us[:kk]), _fit_side(ts[kk:], us[kk:])
    model = np.vstack([np.array([np.polyval(c, ts[:kk]) for c in c1]).T, np.array([np.polyval(c, ts[kk:]) for c in c2]).T])
    res = us - model
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    # per-axis scatter with the 12 fitted coefficients taken out of the degrees of freedom
    dof = max(2 * len(ts) - 12, 1)
    sig_px = max(math.sqrt(float(np.sum(res**2)) / dof), 0.1)
    rng = np.random.default_rng(seed)
    ys = [solve(us + rng.normal(0.0, sig_px, us.shape))[0][1] for _ in range(mc_draws)]
    sigma = float(np.std(ys)) if mc_draws > 1 else 0.0
    y = float(xy[1])
    t_c_ns = t0 + int(round(tc * 1e9))
    nearest = int(obs.frame[int(np.argmin(np.abs(obs.t_ns - t_c_ns)))])
    return BounceFit(
        t_ns=t_c_ns, frame=nearest, x_mm=float(xy[0]), y_mm=y, distance_to_line_mm=y, sigma_mm=sigma,
        sigma_fit_mm=sigma, sigma_calib_mm=0.0, ci95_mm=(y - Z95 * sigma, y + Z95 * sigma),
        v_in_mm_s=np.zeros(3), v_out_mm_s=np.zeros(3), rms_px=rms, n_in=kk, n_out=len(ts) - kk, method="begira2d",
    )
