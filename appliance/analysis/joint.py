"""One bounce fitted to the tracks of several cameras at once.

Each camera alone measures the contact through its own viewing geometry: the contact time, and so
where along the flight the ball touched, is where its two arcs meet in its image, and the depth
along its viewing ray comes only from the ballistic model. Two cameras that look at the bounce
from different places see one flight. Fitting that one flight (one contact, one pair of arcs) to
both cameras' centres constrains it from both viewpoints; averaging the two separate calls
(daemon.fusion) cannot, because each call keeps its own wrong contact time and depth. On the
rally preset's two end-of-stretch cameras the linearised standard deviation of the distance drops
by a quarter to a half against the inverse-variance average of the two calls; measured on rendered
shots (bench.accuracy_pair, 640x360) the mean error dropped by 18 % (3.86 -> 3.16 mm) and the
largest by 35 % (24.4 -> 15.8 mm).

The cameras' frame clocks need not agree exactly: each further camera gets a time offset with a
prior (`sync_s`, the installer's figure of how far the clocks may be apart). The flight seen twice
determines the offset well, so an offset far beyond the prior is fitted, not hidden, and then
refused (JointError): something is wrong with that camera's times. Each camera's calibration may
move within twice its own uncertainty (its parameter covariance; CAL_PRIOR_SCALE), because two
calibrations made from clicked marks never agree exactly, and a flight that must satisfy both
would otherwise be bent by their disagreement. A camera whose residuals still grow well past its
own fit's is refused too; the daemon then falls back to averaging the separate calls.

Each camera's own fit (bounce.fit_bounce) provides the start, its window and rejected points, and
its residual scale: a camera's residuals count in units of its own rms, so the less precise camera
weighs less.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares

from appliance.analysis.bounce import (
    FLIGHT_STEPS, Z95, BallisticParams, BounceError, BounceFit, Observations, _between_contacts, _cal_residuals,
    _correlation_inflation, _frame_dt_s, _unphysical, _window, between_bounds, central_jacobian, inverse,
)
from appliance.analysis.calibration import Calibration
from appliance.log import log_event

log = logging.getLogger("courtside.analysis.joint")

SYNC_S = 0.001  # default prior on a camera's clock offset from the first one
MAX_RMS_GROWTH = 1.5  # a camera's residuals may grow this much (plus RMS_SLACK_PX) over its own fit's
RMS_SLACK_PX = 0.3
MAX_OFFSET_SYNCS = 4.0  # a fitted clock offset beyond this many sync_s is not believed
# How far each calibration may move, in its own standard deviations (its parameter covariance from
# the marks). That covariance understates how far two calibrations from clicked marks and a lab
# board disagree. On the two-camera rally bench, twice it gave mean 3.78 -> 3.65 mm on the dev shots
# and 3.30 -> 3.16 mm held out (gain +0.14, bootstrap +0.03..+0.26); the intervals are 4 % wider,
# with no more TOO_CLOSE_TO_CALL. 0.5x and none were worse; 3x and 4x no better.
CAL_PRIOR_SCALE = 2.0


class JointError(BounceError):
    """The cameras' tracks do not make one flight (their clocks or calibrations disagree)."""


@dataclass(frozen=True)
class View:
    """One camera's part: its track, calibration and own fit of the bounce."""

    name: str
    obs: Observations
    cal: Calibration
    fit: BounceFit


@dataclass
class _Part:
    name: str
    cal: Calibration
    uv_obs: np.ndarray  # distorted, as observed
    t_s: np.ndarray  # seconds from the common origin
    w: np.ndarray
    scale_px: float  # the camera's own residual scale
    own_rms_px: float
    c0: np.ndarray  # the calibration's parameters ...
    basis: np.ndarray  # ... and the directions (scaled by their standard deviation) they may move in

    def residuals(self, p9: np.ndarray, offset_s: float, z: np.ndarray, r_mm: float, kd: float) -> np.ndarray:
        cal = self.cal if not len(z) else self.cal.with_params(self.c0 + self.basis @ z)
        return _cal_residuals(p9, cal, self.uv_obs, self.t_s + offset_s, r_mm, kd, self.w) / self.scale_px


def _calibration_basis(cal: Calibration) -> np.ndarray:
    """Columns: the calibration's principal directions of uncertainty, each CAL_PRIOR_SCALE standard
    deviations long (a unit move costs as much as one unit of a camera's residual)."""
    if cal.param_cov is None:
        return np.zeros((len(cal.params()), 0))
    lam, vec = np.linalg.eigh(np.asarray(cal.param_cov, float))
    ok = lam > 1e-12 * max(float(lam.max()), 1e-30)
    return vec[:, ok] * (CAL_PRIOR_SCALE * np.sqrt(lam[ok]))


def _part(v: View, t0_ns: int, params: BallisticParams) -> _Part:
    t_all = (v.obs.t_ns - t0_ns).astype(float) * 1e-9
    tc = (v.fit.t_ns - t0_ns) * 1e-9
    frame_dt = _frame_dt_s(t_all)
    lo, hi = _window(t_all, tc, params.window_frames * frame_dt)
    sel = np.arange(len(v.obs))[lo:hi]
    sub = v.obs.subset(sel)
    t_s = t_all[sel]
    # the camera's own fit's strays, a streak bent by the contact, and the centres past the flight's
    # other contacts with the court (where its arcs meet the court again, bounce.arc_span_s), or past
    # the landings its track showed and the own fit was kept between (its bounds_ns): those belong
    # to another pair of arcs
    landings = _between_contacts(sub.t_ns, v.fit, params, frame_dt)
    if v.fit.bounds_ns is not None:
        landings &= between_bounds(sub.t_ns, v.fit.bounds_ns, params, frame_dt)
    keep = ~np.isin(sub.frame, v.fit.outliers) & (np.abs(t_s - tc) >= 0.5 * params.exposure_s) & landings
    sub = sub.subset(keep)
    scale = max(float(v.fit.rms_px), params.sigma_floor_px)
    return _Part(v.name, v.cal, sub.uv, t_s[keep], sub.weights(), scale, float(v.fit.rms_px), v.cal.params(),
                 _calibration_basis(v.cal))


class _Layout:
    """Where each unknown sits: the flight (9), a clock offset per further camera, then each
    camera's calibration moves (in units of their standard deviation)."""

    def __init__(self, parts: Sequence[_Part]) -> None:
        self.parts = parts
        self.n_off = len(parts) - 1
        self.z_slices = []
        at = 9 + self.n_off
        for q in parts:
            self.z_slices.append(slice(at, at + q.basis.shape[1]))
            at += q.basis.shape[1]
        self.size = at

    def offset(self, p: np.ndarray, i: int) -> float:
        return 0.0 if i == 0 else float(p[8 + i])

    def data(self, p: np.ndarray, r_mm: float, kd: float, i: int) -> np.ndarray:
        return self.parts[i].residuals(p[:9], self.offset(p, i), p[self.z_slices[i]], r_mm, kd)

    def stack(self, p: np.ndarray, r_mm: float, kd: float, sync_s: float) -> np.ndarray:
        """Every camera's residuals in units of its own scale, then the priors: the clocks' offsets
        and the calibrations' moves."""
        out = [self.data(p, r_mm, kd, i) for i in range(len(self.parts))]
        out.append(p[9:9 + self.n_off] / sync_s)
        out.append(p[9 + self.n_off:])
        return np.concatenate(out)


def _solve(views: Sequence[View], params: BallisticParams, sync_s: float) -> tuple[_Layout, np.ndarray, int, list[float]]:
    """One flight fitted to every view's centres: the layout, its unknowns, the time origin (ns) and
    each camera's rms (px) against that flight."""
    if len(views) < 2:
        raise JointError("a joint fit needs two cameras", reason="one_camera")
    if sync_s <= 0:
        raise ValueError("sync_s must be positive")
    t0 = int(min(int(v.fit.t_ns) for v in views))
    lay = _Layout([_part(v, t0, params) for v in views])
    r_mm, kd = params.ball_radius_mm, params.drag_per_mm
    best = min(views, key=lambda v: v.fit.sigma_mm)
    p0 = np.zeros(lay.size)
    p0[:9] = np.concatenate([[(best.fit.t_ns - t0) * 1e-9, best.fit.x_mm, best.fit.y_mm], best.fit.v_in_mm_s, best.fit.v_out_mm_s])
    scale = np.ones(lay.size)
    scale[:9] = [1e-3, 10, 10, 100, 100, 100, 100, 100, 100.0]
    scale[9:9 + lay.n_off] = 1e-3
    # Plain least squares: each camera's own fit has already rejected its strays, and a robust loss
    # would also soften the priors, letting a clock offset of a whole frame pass for a fit.
    sol = least_squares(lambda p: lay.stack(p, r_mm, kd, sync_s), p0, method="trf", x_scale=scale, max_nfev=300)
    rms = []
    for i, q in enumerate(lay.parts):
        r = lay.data(sol.x, r_mm, kd, i).reshape(-1, 2) * q.scale_px
        rms.append(float(np.sqrt(np.mean(np.sum(r * r, axis=1)))))
    return lay, sol.x, t0, rms


def rms_growth(views: Sequence[View], params: BallisticParams = BallisticParams(), sync_s: float = SYNC_S) -> dict[str, float]:
    """How much each camera's residuals grow when one flight is fitted to every view's centres:
    its rms against that flight over its own fit's. No refusal: for cameras whose calls contradict
    each other (daemon.fusion), where the camera whose track the shared flight bends least is the
    one to believe."""
    lay, _, _, rms = _solve(views, params, sync_s)
    return {q.name: r / max(q.own_rms_px, 1e-9) for q, r in zip(lay.parts, rms)}


def fit_joint(views: Sequence[View], params: BallisticParams = BallisticParams(), sync_s: float = SYNC_S) -> BounceFit:
    """The bounce fitted to every view's centres at once (method "joint"); its frame is the first
    view's. Raises JointError when the views do not make one flight, BounceError when the joint
    flight is not a bounce."""
    lay, p, t0, rms = _solve(views, params, sync_s)
    r_mm, kd = params.ball_radius_mm, params.drag_per_mm
    offsets = p[9:9 + lay.n_off]
    if np.any(np.abs(offsets) > MAX_OFFSET_SYNCS * sync_s):  # the data pull the clocks apart, past the prior
        worst = int(np.argmax(np.abs(offsets)))
        raise JointError(f"camera {lay.parts[worst + 1].name}'s track fits the flight only with its clock "
                         f"{1e3 * offsets[worst]:+.1f} ms off camera {lay.parts[0].name}'s",
                         hint="check that the cameras' clocks agree, or set analysis.camera_sync_ms to how far apart they may be",
                         reason="cameras_disagree")
    for q, r in zip(lay.parts, rms):
        if r > MAX_RMS_GROWTH * q.own_rms_px + RMS_SLACK_PX:
            raise JointError(f"camera {q.name}'s track does not fit the flight the cameras make together "
                             f"(rms {r:.2f} px against {q.own_rms_px:.2f} px alone)",
                             hint="check that the cameras' clocks agree (analysis.camera_sync_ms) and their calibrations",
                             reason="cameras_disagree")
    why = _unphysical(p[:9], params)
    if why:
        raise BounceError(f"the joint bounce is not physical ({why})", reason="no_bounce")
    dt = np.concatenate([q.t_s + lay.offset(p, i) - p[0] for i, q in enumerate(lay.parts)])
    n_in, n_out = int(np.sum(dt < 0)), int(np.sum(dt >= 0))
    sig_fit, sig_cal = _uncertainty(p, lay, r_mm, kd, sync_s)
    sigma = params.ci_inflation * math.hypot(sig_fit, sig_cal)
    y = float(p[2])
    t_c_ns = t0 + int(round(p[0] * 1e9))
    first = views[0]
    nearest = int(first.obs.frame[int(np.argmin(np.abs(first.obs.t_ns - t_c_ns)))])
    fit = BounceFit(
        t_ns=t_c_ns, frame=nearest, x_mm=float(p[1]), y_mm=y, distance_to_line_mm=y, sigma_mm=sigma,
        sigma_fit_mm=sig_fit, sigma_calib_mm=sig_cal, ci95_mm=(y - Z95 * sigma, y + Z95 * sigma),
        v_in_mm_s=p[3:6].copy(), v_out_mm_s=p[6:9].copy(), rms_px=float(np.sqrt(np.mean(np.square(rms)))),
        n_in=n_in, n_out=n_out, method="joint",
    )
    log_event(log, "joint_fit", cameras=",".join(v.name for v in views), y_mm=round(y, 2), sigma_mm=round(sigma, 2),
              offsets_ms=",".join(f"{1e3 * o:.2f}" for o in p[9:9 + lay.n_off]), rms_px=",".join(f"{x:.2f}" for x in rms))
    return fit


def _uncertainty(p: np.ndarray, lay: _Layout, r_mm: float, kd: float, sync_s: float) -> tuple[float, float]:
    """Standard deviations of y_c from the centres and from the calibrations (linearised): the
    covariance with the calibrations held, and what freeing them (within their priors) adds."""

    def res(q: np.ndarray) -> np.ndarray:
        return lay.stack(q, r_mm, kd, sync_s)

    steps = np.full(lay.size, 1e-3)
    steps[:9] = FLIGHT_STEPS
    steps[9:9 + lay.n_off] = 1e-5
    J = central_jacobian(res, p, steps)

    def var_y(cols: int) -> float:
        return float(inverse(J[:, :cols].T @ J[:, :cols])[2, 2])

    held = var_y(9 + lay.n_off)
    free = var_y(lay.size)
    r0 = res(p)
    n_data = sum(2 * len(q.t_s) for q in lay.parts)
    dof = max(n_data - 9 - lay.n_off, 1)
    s = max(math.sqrt(float(np.sum(r0[:n_data] ** 2)) / dof), 1.0)  # units of each camera's own rms
    # the cameras' residual correlation along the track, weighted by their points
    infl, start = [], 0
    for i, q in enumerate(lay.parts):
        m = 2 * len(q.t_s)
        infl.append((len(q.t_s), _correlation_inflation(r0[start:start + m].reshape(-1, 2), q.t_s + lay.offset(p, i) - p[0])))
        start += m
    inflation = math.sqrt(sum(n * f * f for n, f in infl) / max(sum(n for n, _ in infl), 1))
    sig_fit = s * math.sqrt(max(held, 0.0)) * inflation
    sig_cal = math.sqrt(max(free - held, 0.0))
    return sig_fit, sig_cal
