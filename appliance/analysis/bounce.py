"""The bounce measured with a physical model: two ballistic arcs meeting on the court.

Model (court mm, z up): the ball centre follows X(t) = c + v·dt + ½·a·dt² (+ a drag jerk term)
with dt = t − t_c, c = (x_c, y_c, r) the centre at contact; v = v_in before, v_out after. Only
the 2D centres are observed, through the calibrated camera; each frame keeps its own timestamp.

Why it works from one camera: for a fixed contact time t_c and no drag, the projection equations
are linear in (x_c, y_c, v_in, v_out), so a dense scan over t_c solves each hypothesis globally
(every direction at once) and the best few seed a robust nonlinear refinement. That avoids the
wrong minima of a ball flying straight at or away from the camera. The linear hypotheses are
solved robustly (seeded on the frames nearest the split, then Huber-reweighted with hard
rejection), so a stray detection or the ball's shadow does not move them; windows are taken by
time, so a gap in the track does not pull far points in. The arcs end where the ball meets the
court again: a low bounce lands a second time within the window (a ball leaving at 1.3 m/s is
back 0.27 s later), so `bounds_ns` keeps a fit to the centres between its neighbouring landings
(measure._between_landings finds them; joint.py cuts each camera's window the same way).

What limits it (accuracy bench, 0.3 px centre noise per axis): the contact's position along the
flight is fixed by where the two arcs meet, which is poorly conditioned when the ball flies
almost along the viewing direction with a shallow descent; the fit's own interval says so. The
ball's image radius and a "no sidespin" prior (v_out ∥ v_in in the court plane) were weighed
with the Fisher information on the bench's geometry and add almost nothing, so neither is used.

Uncertainty: the fit's covariance (residual scale from the data) plus the calibration's, carried
through the implicit-function sensitivity of the solution to the calibration parameters.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
from scipy.optimize import least_squares

from appliance.analysis.calibration import Calibration
from appliance.errors import CourtsideError
from appliance.log import log_event

log = logging.getLogger("courtside.analysis.bounce")

G_MM_S2 = 9806.65
CORE_FRAMES = 6  # frame periods either side of a split that seed its robust solution
GRAVITY = np.array([0.0, 0.0, -G_MM_S2])
Z95 = 1.959964


class BounceError(CourtsideError):
    """No bounce can be measured in these observations."""

    def __init__(self, message: str, hint: str | None = None, reason: str = "no_bounce") -> None:
        super().__init__(message, hint)
        self.reason = reason


@dataclass(frozen=True)
class BallisticParams:
    ball_radius_mm: float = 31.5
    drag_per_mm: float = 0.0  # quadratic drag k: a = g − k·|v|·v (1/mm); 0 = none
    window_frames: int = 18  # frame periods of track used on each side of the bounce
    min_side_frames: int = 4  # observations needed on each side
    exposure_s: float = 0.002  # a frame whose exposure spans the contact sees a bent streak
    huber_px: float = 1.0  # robust loss scale
    reject_sigma: float = 3.5  # outlier rejection after the robust fit (MAD units)
    scan_step_s: float = 0.0005
    starts: int = 3  # best scan minima refined
    sigma_floor_px: float = 0.15  # residual scale never below this (detector bias, compression)
    # multiplies the standard deviation: the linearised interval can miss centre errors that are
    # correlated along the track (the shadow at the contact, shading). Chosen on rendered bounces
    # of seeds 2000-2199, which the accuracy bench (seeds 1000-1199) never uses, so its coverage
    # figure stays an independent check: the smallest value whose intervals hold 96.5 % of the true
    # contacts there (the margin over 95 % is for the two-camera rally views, whose single-camera
    # intervals hold less). It was 2.0 until the second refinement with the flight's radius and
    # blur (2026-12-18), then 1.2 until the centre network's second look (2026-12-25) made the
    # centres better than the residual scale and the correlation allowance assume: 1.2 then held
    # 99.5 % there (98.5 % on the held-out bounces, above the 90-98 %), 1.0 97.0 %, 0.96
    # 96.5 %, 0.9 95.0 %, every one with the same 191 calls and 9 TOO_CLOSE_TO_CALL.
    ci_inflation: float = 0.96
    max_rms_px: float = 3.0  # a fit worse than this is not a bounce
    max_restitution: float = 1.2  # vertical speed out / in: a court returns less than it gets (margin for fit noise)
    max_speedup: float = 1.3  # horizontal speed out / in: friction slows the ball, it never speeds it up
    # A centre near the contact pulls the contact point hardest and is the likeliest to be wrong
    # (ball and shadow merge, the ball sits on a painted line's edge). After the robust fit, the
    # worst of those whose studentized residual (leverage-corrected) exceeds this is dropped; 0: off.
    contact_outlier_t: float = 4.0
    contact_outlier_frames: float = 1.5  # "near the contact": within this many frame periods
    # the scale of those residuals never below the centres' error on the product's path (0.25-0.3
    # px RMS, 0.4-0.6 px near the contact): the fit's own robust scale is often half of that, and
    # with it ordinary near-contact errors (0.4-1 px) passed for outliers (dev seeds 2040-2159)
    contact_outlier_floor_px: float = 0.3
    # judge those centres by refitting without each (bounce._deleted_t2) instead of the
    # linearised studentized residual. For the fit that makes the call (measure's second pass):
    # in the first pass a drop moves the flight, and with it the radius and blur the centres near
    # the contact are fitted again with (held-out seed 1193 at 1/500 s: 1 -> 17 mm with it there).
    contact_outlier_refit: bool = False


@dataclass
class Observations:
    """2D ball centres with their own timestamps (frames may be missing)."""

    frame: np.ndarray  # (n,) int
    t_ns: np.ndarray  # (n,) int64
    uv: np.ndarray  # (n, 2) distorted image px
    radius_px: np.ndarray  # (n,)
    # (n,) how much each centre counts in the fit, relative to a typical one: the inverse of its
    # expected error (measure.centre_weights); None: all alike
    weight: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self, mask: np.ndarray) -> "Observations":
        w = None if self.weight is None else self.weight[mask]
        return Observations(self.frame[mask], self.t_ns[mask], self.uv[mask], self.radius_px[mask], w)

    def weights(self) -> np.ndarray:
        return np.ones(len(self.frame)) if self.weight is None else np.asarray(self.weight, float)


@dataclass
class BounceFit:
    t_ns: int
    frame: int  # the frame nearest the contact
    x_mm: float
    y_mm: float
    distance_to_line_mm: float
    sigma_mm: float  # total standard deviation of distance_to_line_mm
    sigma_fit_mm: float
    sigma_calib_mm: float
    ci95_mm: tuple[float, float]
    v_in_mm_s: np.ndarray
    v_out_mm_s: np.ndarray
    rms_px: float  # of the residuals as weighted (Observations.weight): px of a typical centre
    n_in: int
    n_out: int
    outliers: list[int] = field(default_factory=list)  # frame numbers rejected
    method: str = "ballistic"
    # the neighbouring landings the fit was kept between (fit_bounce's bounds_ns), or None
    bounds_ns: tuple[int, int] | None = None


# --------------------------------------------------------------------------- model
def _positions(p: np.ndarray, dt: np.ndarray, r_mm: float, k: float) -> np.ndarray:
    """Ball centres (n, 3) at dt = t − t_c for parameters p = (t_c, x_c, y_c, v_in(3), v_out(3))."""
    c = np.array([p[1], p[2], r_mm])
    if k <= 0:  # no drag (the fits' usual case, and their hot path): both arcs at once
        d = dt[:, None]
        v = np.where(d < 0, p[3:6], p[6:9])
        return c + v * d + 0.5 * GRAVITY * d * d
    out = np.empty((len(dt), 3))
    for sel, v in ((dt < 0, p[3:6]), (dt >= 0, p[6:9])):
        d = dt[sel][:, None]
        a = GRAVITY.copy()
        jerk = np.zeros(3)
        if k > 0:
            s = float(np.linalg.norm(v))
            a = GRAVITY - k * s * v
            if s > 0:
                jerk = -k * (s * a + (v @ a) / s * v)
        out[sel] = c + v * d + 0.5 * a * d * d + jerk * d**3 / 6.0
    return out


def flight_positions(fit: "BounceFit", dt_s: np.ndarray, ball_radius_mm: float) -> np.ndarray:
    """Ball centres (n, 3) on a fit's two arcs at dt_s from its contact (no drag), as fitted."""
    p = np.concatenate([[0.0, fit.x_mm, fit.y_mm], np.asarray(fit.v_in_mm_s, float), np.asarray(fit.v_out_mm_s, float)])
    return _positions(p, np.asarray(dt_s, float), ball_radius_mm, 0.0)


def flight_radii_px(fit: "BounceFit", cal: Calibration, t_ns: Sequence[int], ball_radius_mm: float) -> np.ndarray:
    """The ball's on-axis image radius (f·tan of its angular radius, as refine's sphere model
    takes it) at each time on the fit's two arcs: the distance the flight puts the ball at, which
    the fit knows far better than any one frame's outline does. NaN where the flight would put the
    ball behind the camera or against its lens."""
    X = flight_positions(fit, (np.asarray(t_ns, float) - fit.t_ns) * 1e-9, ball_radius_mm)
    pc = X @ cal.R.T + np.asarray(cal.tvec, float).reshape(3)
    D = np.linalg.norm(pc, axis=1)
    ok = pc[:, 2] > 1.5 * ball_radius_mm
    out = np.full(len(D), np.nan)
    out[ok] = float(np.asarray(cal.K, float)[0, 0]) * ball_radius_mm / np.sqrt(D[ok] ** 2 - ball_radius_mm**2)
    return out


def flight_blur_px(fit: "BounceFit", cal: Calibration, t_ns: Sequence[int], exposure_s: Sequence[float],
                   ball_radius_mm: float) -> np.ndarray:
    """(n, 2) the ball's image travel during each frame's exposure on the fit's flight; NaN where
    the exposure may span the contact (the streak bends there; within a whole exposure of the
    fitted contact, whose time is itself a millisecond or two off) or the ball is behind the
    camera."""
    t = (np.asarray(t_ns, float) - fit.t_ns) * 1e-9
    half = 0.5 * np.asarray(exposure_s, float)
    ends = flight_positions(fit, np.concatenate([t - half, t + half]), ball_radius_mm)
    pc = ends @ cal.R.T + np.asarray(cal.tvec, float).reshape(3)
    uv = cal.project(ends)
    n = len(t)
    out = uv[n:] - uv[:n]
    bad = (np.abs(t) <= 2 * half) | (pc[:n, 2] <= 1.5 * ball_radius_mm) | (pc[n:, 2] <= 1.5 * ball_radius_mm)
    out[bad] = np.nan
    return out


class _Camera:
    """Pinhole projection in ideal (undistorted) pixels of one calibration."""

    def __init__(self, cal: Calibration) -> None:
        self.K = np.asarray(cal.K, float)
        self.Kinv = np.linalg.inv(self.K)
        self.R = cal.R
        self.t = np.asarray(cal.tvec, float).reshape(3)

    def project(self, X: np.ndarray, r_mm: float) -> np.ndarray:
        pc = X @ self.R.T + self.t
        # Centre of the sphere's outline ellipse: (x, y)·z / (z² − r²) (not the projected centre).
        s = pc[:, 2] / (pc[:, 2] ** 2 - r_mm**2)
        xn, yn = pc[:, 0] * s, pc[:, 1] * s
        K = self.K
        return np.column_stack([K[0, 0] * xn + K[0, 1] * yn + K[0, 2], K[1, 1] * yn + K[1, 2]])


@dataclass(frozen=True)
class _Rays:
    """What the linear solve needs of a set of observed centres that no contact time changes: for
    u and v, the rows L = x_k·R₃ − R_k and the constant part x_k·t₃ of (a·R₃ − R_k)·X = t_k − a·t₃.
    A scan solves hundreds of contact times on the same centres; these are made once."""

    L: tuple[np.ndarray, np.ndarray]  # (n, 3) each
    c: tuple[np.ndarray, np.ndarray]  # (n,) each: x_k·t₃ (t_k is subtracted where it is used)

    @staticmethod
    def of(cam: _Camera, uv_ideal: np.ndarray) -> "_Rays":
        n = len(uv_ideal)
        xn = (np.column_stack([uv_ideal, np.ones(n)]) @ cam.Kinv.T)[:, :2]
        R, t = cam.R, cam.t
        L = tuple(xn[:, k : k + 1] * R[2][None, :] - R[k][None, :] for k in (0, 1))
        c = tuple(xn[:, k] * t[2] for k in (0, 1))
        return _Rays(L, c)  # type: ignore[arg-type]

    def subset(self, lo: int, hi: int) -> "_Rays":
        return _Rays((self.L[0][lo:hi], self.L[1][lo:hi]), (self.c[0][lo:hi], self.c[1][lo:hi]))


@dataclass(frozen=True)
class _Design:
    """The linear system of one contact time before its rows are weighted: (M, rhs) for u and v."""

    dt: np.ndarray
    r_mm: float
    rows: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

    @staticmethod
    def of(cam: _Camera, rays: _Rays, dt: np.ndarray, r_mm: float) -> "_Design":
        before = (dt < 0)[:, None]
        b = np.zeros((len(dt), 3))
        b[:, 2] = r_mm
        b += 0.5 * GRAVITY[None, :] * (dt**2)[:, None]
        rows = []
        for k in (0, 1):
            L = rays.L[k]
            Ld = L * dt[:, None]
            rows.append((np.column_stack([L[:, 0], L[:, 1], np.where(before, Ld, 0.0), np.where(before, 0.0, Ld)]),
                         np.sum(L * b, axis=1) + rays.c[k] - cam.t[k]))
        return _Design(dt, r_mm, tuple(rows))  # type: ignore[arg-type]

    def solve(self, cam: _Camera, w: np.ndarray) -> np.ndarray | None:
        """(x_c, y_c, v_in, v_out), the observations weighted by w; the second pass divides each
        row by the depth the first gives, so that the rows measure pixels."""
        depth = np.ones(len(self.dt))
        theta = None
        for _ in range(2):
            scale = w * cam.K[0, 0] / depth
            try:
                theta = np.linalg.lstsq(np.vstack([scale[:, None] * M for M, _ in self.rows]),
                                        np.concatenate([-scale * c for _, c in self.rows]), rcond=None)[0]
            except np.linalg.LinAlgError:
                return None
            X = _positions(np.concatenate([[0.0], theta]), self.dt, self.r_mm, 0.0)
            depth = np.maximum((X @ cam.R.T + cam.t)[:, 2], 1.0)
        return theta


def _linear_solve(cam: _Camera, uv_ideal: np.ndarray, dt: np.ndarray, r_mm: float, w: np.ndarray,
                  rays: _Rays | None = None) -> np.ndarray | None:
    """(x_c, y_c, v_in, v_out) for a fixed t_c, no drag: DLT rows reweighted to ≈ pixel units.

    Each observation gives two rows (a·R₃ − R_k)·X = t_k − a·t₃ with X linear in the unknowns.
    `rays`: _Rays.of(cam, uv_ideal), where the caller has it."""
    return _Design.of(cam, _Rays.of(cam, uv_ideal) if rays is None else rays, dt, r_mm).solve(cam, w)


def _robust_linear_solve(
    cam: _Camera, uv_ideal: np.ndarray, dt: np.ndarray, r_mm: float, huber_px: float, core_s: float,
    w_obs: np.ndarray | None = None, rays: _Rays | None = None,
) -> tuple[np.ndarray | None, np.ndarray]:
    """_linear_solve started on the frames nearest the contact (|dt| <= core_s), then grown to the
    whole window with Huber weights and hard rejection, so that stray detections (a shoe, the
    ball's shadow while the ball is above the view) do not move the hypothesis. Returns the
    solution and the final weights.

    A stray inside the core itself (a false detection where the ball enters the view, five frames
    before the contact) can bend the start so far that the growth rejects the true points of that
    side instead: where a side keeps fewer than three points, the start is made again on half the
    core, and the solution that keeps more points on its weaker side is returned."""
    rays = _Rays.of(cam, uv_ideal) if rays is None else rays
    theta, w = _grown_linear_solve(cam, uv_ideal, dt, r_mm, huber_px, core_s, w_obs, rays)
    if _weaker_side(w, dt) >= 3:
        return theta, w
    theta2, w2 = _grown_linear_solve(cam, uv_ideal, dt, r_mm, huber_px, 0.5 * core_s, w_obs, rays)
    if theta2 is not None and (theta is None or _weaker_side(w2, dt) > _weaker_side(w, dt)):
        return theta2, w2
    return theta, w


def _weaker_side(w: np.ndarray, dt: np.ndarray) -> int:
    """Points kept (weight > 0) on the side of the contact that keeps fewer."""
    return int(min(np.sum(w[dt < 0] > 0), np.sum(w[dt >= 0] > 0)))


def _grown_linear_solve(
    cam: _Camera, uv_ideal: np.ndarray, dt: np.ndarray, r_mm: float, huber_px: float, core_s: float,
    w_obs: np.ndarray | None = None, rays: _Rays | None = None,
) -> tuple[np.ndarray | None, np.ndarray]:
    w = (np.abs(dt) <= core_s).astype(float)
    if np.sum(w[dt < 0] > 0) < 3 or np.sum(w[dt >= 0] > 0) < 3:
        w = np.ones(len(dt))
    design = _Design.of(cam, _Rays.of(cam, uv_ideal) if rays is None else rays, dt, r_mm)
    theta = None
    for it in range(5):
        theta = design.solve(cam, w)
        if theta is None:
            return None, w
        r = _residuals(np.concatenate([[0.0], theta]), cam, uv_ideal, dt, r_mm, 0.0, w_obs).reshape(-1, 2)
        e = np.hypot(r[:, 0], r[:, 1])
        w = np.sqrt(np.minimum(1.0, 2.0 * huber_px / np.maximum(e, 1e-9)))  # Huber
        if it >= 2:  # the solution has settled: strays far beyond the loss scale go
            w = np.where(e < 6.0 * huber_px, w, 0.0)
    return theta, w


def _residuals(p: np.ndarray, cam: _Camera, uv: np.ndarray, t_s: np.ndarray, r_mm: float, k: float,
               w: np.ndarray | None = None) -> np.ndarray:
    """Reprojection residuals (u, v per observation), each scaled by its centre's weight `w`:
    in pixels of a typical centre's error, so every threshold in pixels keeps its meaning."""
    X = _positions(p, t_s - p[0], r_mm, k)
    r = cam.project(X, r_mm) - uv
    return (r if w is None else r * w[:, None]).ravel()


# --------------------------------------------------------------------------- scanning
def scan_contact_times(
    cam: _Camera, uv_ideal: np.ndarray, t_s: np.ndarray, r_mm: float, t_lo: float, t_hi: float, step_s: float,
    w: np.ndarray | None = None, w_obs: np.ndarray | None = None,
) -> list[tuple[float, float, np.ndarray]]:
    """(rms_px, t_c, p) for every t_c on a grid, solved linearly (observations weighted by w)."""
    out = []
    w = np.ones(len(t_s)) if w is None else w
    rays = _Rays.of(cam, uv_ideal)
    for tc in np.arange(t_lo, t_hi + 1e-12, step_s):
        dt = t_s - tc
        if np.sum(dt < 0) < 3 or np.sum(dt >= 0) < 3:
            continue
        theta = _linear_solve(cam, uv_ideal, dt, r_mm, w, rays)
        if theta is None:
            continue
        p = np.concatenate([[tc], theta])
        r = _residuals(p, cam, uv_ideal, t_s, r_mm, 0.0, w_obs).reshape(-1, 2)[w > 0]
        out.append((float(np.sqrt(np.mean(np.sum(r * r, axis=1)))), float(tc), p))
    return out


def _local_minima(scan: list[tuple[float, float, np.ndarray]], k: int) -> list[np.ndarray]:
    errs = np.array([s[0] for s in scan])
    idx = [i for i in range(len(errs)) if (i == 0 or errs[i] <= errs[i - 1]) and (i == len(errs) - 1 or errs[i] <= errs[i + 1])]
    idx.sort(key=lambda i: errs[i])
    return [scan[i][2] for i in idx[:k]]


def _frame_dt_s(t_s: np.ndarray) -> float:
    return float(np.median(np.diff(t_s))) if len(t_s) > 1 else 0.02


def _window(t_s: np.ndarray, tc: float, half_s: float) -> tuple[int, int]:
    """Index range of the observations within half_s of tc (by time: a gap does not pull in far points)."""
    lo = int(np.searchsorted(t_s, tc - half_s, side="left"))
    hi = int(np.searchsorted(t_s, tc + half_s, side="right"))
    return lo, hi


def find_bounce_candidates(
    obs: Observations, cal: Calibration, params: BallisticParams = BallisticParams(), max_rms_px: float | None = None
) -> list[tuple[int, float]]:
    """Splits (index of the last point before the contact, rms px) where two arcs meeting on the
    court explain a window of the track, best local minima along the track. 3D-aware: it uses the
    height (the ball must reach z = r) and the speed change, not only the 2D angle."""
    n = len(obs)
    if n < 2 * params.min_side_frames:
        return []
    cam = _Camera(cal)
    uv = cal.undistort_px(obs.uv)
    wts = obs.weights()
    t_s = (obs.t_ns - obs.t_ns[0]).astype(float) * 1e-9
    W = params.window_frames
    half_s = W * _frame_dt_s(t_s)
    errs = np.full(n, np.inf)
    rays = _Rays.of(cam, uv)
    for k in range(params.min_side_frames - 1, n - params.min_side_frames):
        tc = 0.5 * (t_s[k] + t_s[k + 1])
        lo, hi = _window(t_s, tc, half_s)
        if k + 1 - lo < params.min_side_frames - 1 or hi - k - 1 < params.min_side_frames - 1:
            continue
        dt = t_s[lo:hi] - tc
        theta, w = _robust_linear_solve(cam, uv[lo:hi], dt, params.ball_radius_mm, params.huber_px, CORE_FRAMES * half_s / W,
                                        wts[lo:hi], rays.subset(lo, hi))
        if theta is None:
            continue
        p = np.concatenate([[tc], theta])
        if p[5] >= 0 or p[8] <= 0:  # must come down and go up again
            continue
        r = _residuals(p, cam, uv[lo:hi], t_s[lo:hi], params.ball_radius_mm, 0.0, wts[lo:hi]).reshape(-1, 2)
        e = np.sqrt(np.sum(r * r, axis=1))
        if np.sum(w[dt < 0] > 0) < params.min_side_frames - 1 or np.sum(w[dt >= 0] > 0) < params.min_side_frames - 1:
            continue
        # a high quantile over every point of the window: a few strays do not hide a bounce, and
        # a split that explains only part of the window does not pass for one
        errs[k] = float(np.quantile(e, 0.7))
    limit = params.max_rms_px if max_rms_px is None else max_rms_px
    cands = []
    for k in range(n):
        if not np.isfinite(errs[k]) or errs[k] > limit:
            continue
        lo, hi = max(0, k - 3), min(n, k + 4)
        if errs[k] <= np.min(errs[lo:hi]):
            cands.append((k, float(errs[k])))
    # Neighbouring splits of one bounce: keep the best within half a window.
    cands.sort(key=lambda c: c[1])
    kept: list[tuple[int, float]] = []
    for c in cands:
        if all(abs(t_s[c[0]] - t_s[q[0]]) > CORE_FRAMES * half_s / W for q in kept):
            kept.append(c)
    return sorted(kept)


# --------------------------------------------------------------------------- fit
def arc_span_s(v_in_mm_s: Sequence[float], v_out_mm_s: Sequence[float]) -> tuple[float, float]:
    """The times from the contact, (before, after), where the incoming arc last left the court and
    the outgoing arc comes down on it again (no drag: the vertical motion alone). A low bounce lands
    again within the fit's window (a ball leaving at 1.3 m/s is back 0.27 s later, 13 frames at 50
    fps), and the centres beyond belong to another pair of arcs."""
    vz_in, vz_out = float(v_in_mm_s[2]), float(v_out_mm_s[2])
    before = 2.0 * vz_in / G_MM_S2 if vz_in < 0 else -math.inf
    after = 2.0 * vz_out / G_MM_S2 if vz_out > 0 else math.inf
    return before, after


def fit_bounce(
    obs: Observations,
    cal: Calibration,
    params: BallisticParams = BallisticParams(),
    split_index: int | None = None,
    bounds_ns: tuple[int, int] | None = None,
) -> BounceFit:
    """Fit two ballistic arcs meeting on the court around the bounce after `split_index`.
    `bounds_ns`: the ball's contacts with the court before and after this one (the neighbouring
    bounces); only the centres between them, clear of their exposures, belong to these two arcs."""
    if bounds_ns is None:
        return _fit_bounce_window(obs, cal, params, split_index)
    inside = between_bounds(obs.t_ns, bounds_ns, params, _frame_dt_s((obs.t_ns - obs.t_ns[0]).astype(float) * 1e-9))
    if split_index is not None:
        split_index = int(np.sum(inside[: split_index + 1])) - 1
    obs = obs.subset(inside)
    if split_index is not None and not 0 <= split_index < len(obs) - 1:
        raise BounceError("the ball is not seen on both sides of the bounce", reason="ball_not_seen_at_bounce")
    return dataclasses.replace(_fit_bounce_window(obs, cal, params, split_index), bounds_ns=bounds_ns)


def _landing_margin_s(params: BallisticParams, frame_dt_s: float) -> float:
    """How far from another landing a centre must lie to belong to these arcs: a frame whose
    exposure reaches it sees a bent streak, and a landing's time is fitted (a vertical speed 13
    mm/s off moves the next one by 2.7 ms)."""
    return 0.5 * params.exposure_s + 0.25 * frame_dt_s


def between_bounds(t_ns: np.ndarray, bounds_ns: tuple[float, float], params: BallisticParams,
                   frame_dt_s: float) -> np.ndarray:
    """Which of these times lie between two landings (fit_bounce's bounds_ns; ±inf where there is
    none), clear of their exposures (_landing_margin_s)."""
    t = np.asarray(t_ns, np.int64)
    margin_ns = _landing_margin_s(params, frame_dt_s) * 1e9
    return (t > bounds_ns[0] + margin_ns) & (t < bounds_ns[1] - margin_ns)


def _between_contacts(t_ns: np.ndarray, fit: "BounceFit", params: BallisticParams, frame_dt_s: float) -> np.ndarray:
    """Which of these times lie between the fitted arcs' other contacts with the court."""
    before_s, after_s = arc_span_s(fit.v_in_mm_s, fit.v_out_mm_s)
    return between_bounds(t_ns, (fit.t_ns + before_s * 1e9, fit.t_ns + after_s * 1e9), params, frame_dt_s)


def _fit_bounce_window(
    obs: Observations,
    cal: Calibration,
    params: BallisticParams,
    split_index: int | None,
) -> BounceFit:
    n = len(obs)
    if n < 2 * params.min_side_frames:
        raise BounceError(f"only {n} ball positions; the fit needs {2 * params.min_side_frames}", reason="too_few_points")
    if split_index is None:
        cands = find_bounce_candidates(obs, cal, params)
        if not cands:
            raise BounceError("no bounce on the court in the ball's track", hint="the ball may not touch the court in this clip", reason="no_bounce")
        split_index = cands[-1][0]
    t_all = (obs.t_ns - obs.t_ns[0]).astype(float) * 1e-9
    if not 0 <= split_index < n - 1:
        raise BounceError(f"split index {split_index} is outside the track", reason="no_bounce")
    tc0 = 0.5 * (t_all[split_index] + t_all[split_index + 1])
    lo, hi = _window(t_all, tc0, params.window_frames * _frame_dt_s(t_all))
    win = obs.subset(np.arange(n)[lo:hi])
    r_mm = params.ball_radius_mm
    cam = _Camera(cal)
    uv = cal.undistort_px(win.uv)
    wts = win.weights()
    t0 = int(win.t_ns[0])
    t_s = (win.t_ns - t0).astype(float) * 1e-9
    k = split_index - lo
    frame_dt = _frame_dt_s(t_s)
    # Robust weights from a coarse scan of the contact time: the hypothesis keeping most points
    # (then the tightest) decides which points are strays.
    best_w: tuple[int, float, np.ndarray] | None = None
    for tc in np.linspace(t_s[k] - 0.5 * frame_dt, t_s[k + 1] + 0.5 * frame_dt, 9):
        theta, w = _robust_linear_solve(cam, uv, t_s - tc, r_mm, params.huber_px, CORE_FRAMES * frame_dt, wts)
        if theta is None or not np.any(w > 0):
            continue
        e = np.hypot(*_residuals(np.concatenate([[tc], theta]), cam, uv, t_s, r_mm, 0.0, wts).reshape(-1, 2).T)
        cand = (int(np.sum(w > 0)), -float(np.median(e[w > 0])), w)
        if best_w is None or cand[:2] > best_w[:2]:
            best_w = cand
    w0 = best_w[2] if best_w is not None else np.ones(len(t_s))
    scan = scan_contact_times(
        cam, uv, t_s, r_mm, t_s[k] - 0.5 * frame_dt, t_s[k + 1] + 0.5 * frame_dt, params.scan_step_s, w0, wts
    )
    if not scan:
        raise BounceError("the bounce has too few ball positions on one side", reason="ball_not_seen_at_bounce")
    starts = _local_minima(scan, params.starts)

    keep = w0 > 0  # stray points the robust start rejected stay out
    best = None
    for _round in range(3):
        for p0 in starts if best is None else [best.x]:
            sol = _refine(p0, cam, uv, t_s, keep, params, wts)
            if best is None or sol.cost < best.cost:
                best = sol
        # Outlier rejection (paper 001 eq. 10 in robust form): drop points far beyond the spread.
        r = _residuals(best.x, cam, uv, t_s, r_mm, params.drag_per_mm, wts).reshape(-1, 2)
        e = np.hypot(r[:, 0], r[:, 1])
        scale = 1.4826 * np.median(e[keep]) + 1e-9
        # every point is judged again, so one the robust start dropped wrongly comes back
        new_keep = e <= max(params.reject_sigma * scale, 2.0 * params.huber_px)
        exposure_bent = np.abs(t_s - best.x[0]) < 0.5 * params.exposure_s
        new_keep &= ~exposure_bent
        dt = t_s - best.x[0]
        if np.sum(new_keep & (dt < 0)) < params.min_side_frames - 1 or np.sum(new_keep & (dt >= 0)) < params.min_side_frames - 1:
            break
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
        best = _refine(best.x, cam, uv, t_s, keep, params, wts)
    assert best is not None
    drop, refit = _contact_outlier(best.x, cam, uv, t_s, keep, params, wts, frame_dt)
    if drop is not None:
        keep = keep.copy()
        keep[drop] = False
        best = refit if refit is not None else _refine(best.x, cam, uv, t_s, keep, params, wts)
        log_event(log, "bounce_contact_outlier", frame=int(win.frame[drop]))
    p = best.x
    dt = t_s - p[0]
    n_in, n_out = int(np.sum(keep & (dt < 0))), int(np.sum(keep & (dt >= 0)))
    if n_in < params.min_side_frames - 1 or n_out < params.min_side_frames - 1:
        raise BounceError("the ball is not seen on both sides of the bounce", hint="the bounce may be outside the view", reason="ball_not_seen_at_bounce")
    if np.sum(~keep) > max(3, len(keep) // 3):
        raise BounceError("two arcs meeting on the court explain too few of the ball's positions", reason="no_bounce")
    r = _residuals(p, cam, uv, t_s, r_mm, params.drag_per_mm, wts).reshape(-1, 2)[keep]
    rms = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    why = _unphysical(p, params)
    if why:  # a few stray points at one end can bend an arc into a shape no bounce makes
        raise BounceError(f"the fitted bounce is not physical ({why})", reason="no_bounce")
    if rms > params.max_rms_px:
        raise BounceError(f"no ballistic bounce fits the track (rms {rms:.1f} px)", reason="no_bounce")

    sig_fit, sig_cal = _uncertainty(p, cam, cal, win, uv, t_s, keep, params, rms, wts)
    sigma = params.ci_inflation * math.hypot(sig_fit, sig_cal)
    y = float(p[2])
    t_c_ns = t0 + int(round(p[0] * 1e9))
    nearest = int(win.frame[int(np.argmin(np.abs(win.t_ns - t_c_ns)))])
    v_out = p[6:9]
    fit = BounceFit(
        t_ns=t_c_ns, frame=nearest, x_mm=float(p[1]), y_mm=y, distance_to_line_mm=y, sigma_mm=sigma,
        sigma_fit_mm=sig_fit, sigma_calib_mm=sig_cal, ci95_mm=(y - Z95 * sigma, y + Z95 * sigma),
        v_in_mm_s=p[3:6].copy(), v_out_mm_s=v_out.copy(), rms_px=rms, n_in=n_in, n_out=n_out,
        outliers=[int(f) for f in win.frame[~keep]],
    )
    log_event(log, "bounce_fit", x_mm=round(fit.x_mm, 1), y_mm=round(y, 2), sigma_mm=round(sigma, 2), rms_px=round(rms, 3), n_in=n_in, n_out=n_out)
    return fit


def _contact_outlier(
    p: np.ndarray, cam: _Camera, uv: np.ndarray, t_s: np.ndarray, keep: np.ndarray, params: BallisticParams,
    wts: np.ndarray, frame_dt: float,
) -> tuple[int | None, Any]:
    """The index of the centre near the contact that the fit explains worst, if it is an outlier,
    and the fit without it where judging it took that fit (else None: the caller fits it).

    Near the contact one point has high leverage: the fit bends towards it and its raw residual
    looks small. Its studentized residual e'(I - H_ii)^-1 e / s^2 (H the hat matrix of the
    linearised fit, s a robust residual scale) measures how far it lies from what the others
    predict without refitting once per point. With `contact_outlier_refit` a point whose figure
    exceeds half the threshold is judged again with the fit redone without it (_deleted_t2): where
    few centres lie on one side a point's leverage comes near 1 and the linearisation no longer
    holds.
    """
    if params.contact_outlier_t <= 0:
        return None, None
    idx = np.flatnonzero(keep)
    r_mm, kd = params.ball_radius_mm, params.drag_per_mm

    def res(q: np.ndarray) -> np.ndarray:
        return _residuals(q, cam, uv[idx], t_s[idx], r_mm, kd, wts[idx])

    J = central_jacobian(res, p, FLIGHT_STEPS)
    H = J @ inverse(J.T @ J) @ J.T
    e = res(p).reshape(-1, 2)
    scale = max(float(np.median(np.hypot(e[:, 0], e[:, 1]))) / 1.1774, params.contact_outlier_floor_px)  # 1.1774: a 2D normal's median radius
    dt = t_s - p[0]
    n_in, n_out = int(np.sum(keep & (dt < 0))), int(np.sum(keep & (dt >= 0)))
    worst, worst_t2, worst_fit = None, params.contact_outlier_t ** 2, None
    for j, i in enumerate(idx):
        if abs(dt[i]) >= params.contact_outlier_frames * frame_dt:
            continue
        # each side keeps enough points without it
        if min(n_in - (dt[i] < 0), n_out - (dt[i] >= 0)) < params.min_side_frames - 1:
            continue
        try:
            t2 = float(e[j] @ np.linalg.solve(np.eye(2) - H[2 * j:2 * j + 2, 2 * j:2 * j + 2], e[j])) / scale ** 2
        except np.linalg.LinAlgError:  # a point the fit passes through exactly
            t2 = math.inf if params.contact_outlier_refit else -1.0
        # the refit where the linearised figure is not clearly ordinary (it rarely is near the
        # contact: a refit costs ~10 ms, and measure_track fits every bounce in the window)
        fit = None
        if params.contact_outlier_refit and t2 > (0.5 * params.contact_outlier_t) ** 2:
            try:
                t2, fit = _deleted_t2(int(i), p, cam, uv, t_s, keep, params, wts, scale)
            except np.linalg.LinAlgError:
                continue
        if t2 > worst_t2:
            worst, worst_t2, worst_fit = int(i), t2, fit
    return worst, worst_fit


def _deleted_t2(i: int, p: np.ndarray, cam: _Camera, uv: np.ndarray, t_s: np.ndarray, keep: np.ndarray,
                params: BallisticParams, wts: np.ndarray, scale: float) -> tuple[float, Any]:
    """Point i's squared deleted residual in units of its variance, and the fit without it (the
    call's fit where i is dropped): the flight fitted without it
    predicts where it should be, and the miss e is weighed against the centres' scale and the
    prediction's own uncertainty, e'(scale²(I + J_i C J_i'))^-1 e (C = (J'J)^-1 of that fit). On a
    linear fit it equals the studentized residual; on held-out seed 1193 at 1/4000 s (five
    centres after the contact, the first 3 px off, 38 mm in the call) it is 6.0 where the
    linearised one is 3.4."""
    r_mm, kd = params.ball_radius_mm, params.drag_per_mm
    without = keep.copy()
    without[i] = False
    fit = _refine(p, cam, uv, t_s, without, params, wts)
    q = fit.x
    rest, one = np.flatnonzero(without), slice(i, i + 1)
    J = central_jacobian(lambda z: _residuals(z, cam, uv[rest], t_s[rest], r_mm, kd, wts[rest]), q, FLIGHT_STEPS)
    J_i = central_jacobian(lambda z: _residuals(z, cam, uv[one], t_s[one], r_mm, kd, wts[one]), q, FLIGHT_STEPS)
    e = _residuals(q, cam, uv[one], t_s[one], r_mm, kd, wts[one])
    V = scale ** 2 * (np.eye(2) + J_i @ inverse(J.T @ J) @ J_i.T)
    return float(e @ np.linalg.solve(V, e)), fit


def _unphysical(p: np.ndarray, params: BallisticParams) -> str | None:
    """Why the two arcs cannot be a ball bouncing on a court, or None."""
    vz_in, vz_out = float(p[5]), float(p[8])
    if vz_in >= 0 or vz_out <= 0:
        return "the ball must come down and go up again"
    if vz_out > params.max_restitution * -vz_in:
        return f"it leaves {vz_out / -vz_in:.1f}x faster upwards than it came down"
    h_in, h_out = math.hypot(p[3], p[4]), math.hypot(p[6], p[7])
    if h_out > params.max_speedup * max(h_in, 1.0):
        return f"it leaves {h_out / max(h_in, 1.0):.1f}x faster along the court than it came"
    return None


def _refine(p0: np.ndarray, cam: _Camera, uv: np.ndarray, t_s: np.ndarray, keep: np.ndarray, params: BallisticParams,
            wts: np.ndarray | None = None):
    r_mm, kd = params.ball_radius_mm, params.drag_per_mm
    u, t = uv[keep], t_s[keep]
    w = None if wts is None else wts[keep]
    scale = np.array([1e-3, 10, 10, 100, 100, 100, 100, 100, 100.0])
    return least_squares(
        lambda p: _residuals(p, cam, u, t, r_mm, kd, w), p0, method="trf", loss="soft_l1",
        f_scale=params.huber_px, x_scale=scale, max_nfev=200,
    )


def _uncertainty(
    p: np.ndarray, cam: _Camera, cal: Calibration, win: Observations, uv: np.ndarray, t_s: np.ndarray,
    keep: np.ndarray, params: BallisticParams, rms: float, wts: np.ndarray | None = None,
) -> tuple[float, float]:
    """Standard deviations of y_c from the fit and from the calibration (linearised)."""
    r_mm, kd = params.ball_radius_mm, params.drag_per_mm
    u, t = uv[keep], t_s[keep]
    w = None if wts is None else wts[keep]

    def res(q: np.ndarray) -> np.ndarray:
        return _residuals(q, cam, u, t, r_mm, kd, w)

    J = central_jacobian(res, p, FLIGHT_STEPS)
    JtJ_inv = inverse(J.T @ J)
    m = J.shape[0]
    dof = max(m - len(p), 1)
    r0 = res(p)
    sigma_px = max(math.sqrt(float(np.sum(r0**2)) / dof), params.sigma_floor_px)
    sig_fit = sigma_px * math.sqrt(max(JtJ_inv[2, 2], 0.0)) * _correlation_inflation(r0.reshape(-1, 2), t - p[0])

    if cal.param_cov is None:
        return sig_fit, 0.0
    # The calibration moves both the projection and the undistortion of the observations.
    c0 = cal.params()
    cstd = np.sqrt(np.maximum(np.diag(cal.param_cov), 1e-30))
    obs_uv = win.uv[keep]
    cols = []
    for i in range(len(c0)):
        h = np.zeros(len(c0))
        h[i] = cstd[i]
        rp = _cal_residuals(p, cal.with_params(c0 + h), obs_uv, t, r_mm, kd, w)
        rm = _cal_residuals(p, cal.with_params(c0 - h), obs_uv, t, r_mm, kd, w)
        cols.append((rp - rm) / (2 * cstd[i]))
    Jc = np.column_stack(cols)
    dp_dc = -JtJ_inv @ J.T @ Jc  # implicit-function sensitivity of the solution
    g = dp_dc[2]
    sig_cal = math.sqrt(max(float(g @ cal.param_cov @ g), 0.0))
    return sig_fit, sig_cal


FLIGHT_STEPS = np.array([1e-5, 0.05, 0.05, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5])  # t_c s, x y mm, v_in v_out mm/s


def central_jacobian(res: Callable[[np.ndarray], np.ndarray], p: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """The Jacobian of `res` at `p` by central differences of the given steps, one per parameter."""
    return np.column_stack([(res(p + e) - res(p - e)) / (2 * e[i]) for i, e in enumerate(np.diag(steps))])


def inverse(A: np.ndarray) -> np.ndarray:
    """A's inverse, or its pseudo-inverse where A is singular (a parameter the data do not fix)."""
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(A)


def _correlation_inflation(r: np.ndarray, dt: np.ndarray) -> float:
    """sqrt((1 + ρ) / (1 − ρ)) for the lag-1 autocorrelation ρ of the residuals along each arc.

    White centre noise averages down over the frames; a detector error that drifts slowly along
    the track (a lit top pulling the centre, blur changing with speed) does not, and the residuals
    show it as correlation between neighbouring frames: the effective number of frames shrinks."""
    num = den = 0.0
    for side in (dt < 0, dt >= 0):
        q = r[side]
        if len(q) < 3:
            continue
        q = q - q.mean(axis=0)
        num += float(np.sum(q[1:] * q[:-1]))
        den += float(np.sum(q * q))
    rho = min(max(num / den, 0.0), 0.8) if den > 0 else 0.0
    return math.sqrt((1.0 + rho) / (1.0 - rho))


def _cal_residuals(p: np.ndarray, cal: Calibration, obs_uv: np.ndarray, t_s: np.ndarray, r_mm: float, k: float,
                   w: np.ndarray | None = None) -> np.ndarray:
    return _residuals(p, _Camera(cal), cal.undistort_px(obs_uv), t_s, r_mm, k, w)


def observations_from_points(frames: Sequence[int], t_ns: Sequence[int], uv: np.ndarray, radius_px: Sequence[float] | None = None) -> Observations:
    uv = np.asarray(uv, float).reshape(-1, 2)
    r = np.zeros(len(uv)) if radius_px is None else np.asarray(radius_px, float)
    return Observations(np.asarray(frames, int), np.asarray(t_ns, np.int64), uv, r)
