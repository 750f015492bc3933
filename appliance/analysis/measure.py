"""The measurement pipeline: frames → detector → tracker → bounce fit → verdict, timed per stage.

`measure_frames` takes plain arrays so the daemon can hand it what the recorder's reader gives;
`measure_clip` decodes a TS clip with PyAV (frame times from the PTS). Every way a measurement
can fail on real footage ends in a NO_BOUNCE with a reason, or a typed error with a hint.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from appliance.analysis.bounce import (BallisticParams, BounceError, BounceFit, Observations, arc_span_s,
                                      find_bounce_candidates, fit_bounce, flight_blur_px, flight_radii_px)
from appliance.analysis.calibration import Calibration
from appliance.analysis.streaming import detect_while_decoding
from appliance.analysis.verdict import NO_BOUNCE, decide
from appliance.errors import CourtsideError, UsageError
from appliance.log import log_event

log = logging.getLogger("courtside.analysis.measure")

METHODS = ("ballistic", "begira2d")
CONFIDENT_SIGMA_MM = 25.0  # a fit this sure of its contact is a bounce, wherever it lies
# A refined centre is 0.3 of the detector's and 0.7 of the sphere fit's: the two miss the
# silhouette centre largely independently. Chosen on the 120 dev bounces (seeds 2040-2159): with
# the clip's light found as refine.light_costs finds it since 2026-12-18, shares 0.5 / 0.3 / 0.15
# gave a mean error of 2.58 / 2.40 / 2.42 mm (0.5 -> 0.3 paired -0.18 mm, bootstrap -0.34..-0.03).
# Where the clip's light cannot be judged (balls under refine's light_min_radius_px, as on the
# 640x360 rally cameras) the fit shades without it and its centres are as before, when half was
# best (0.35 and 0.65: 3.07 and 3.00 against 2.99 mm); 0.3 there cost a camera alone 0.7 mm on the
# two-camera rally bench (bench.accuracy_pair). A new model or fit needs both checked again.
# The timings_ms keys of the work after detection, in the order it runs (the benches add them up).
STAGES_AFTER_DETECTION = ("track", "centre", "refine", "fit", "verdict")
DETECTOR_CENTRE_SHARE = 0.3
DETECTOR_CENTRE_SHARE_NO_LIGHT = 0.5


class ClipError(CourtsideError):
    """The clip cannot be decoded."""


@dataclass(frozen=True)
class CourtGeometry:
    """What the measurement needs of the court (CourtConfig has these fields)."""

    line_width_mm: float = 50.0
    ball_diameter_mm: float = 63.0
    contact_radius_mm: float = 12.0
    line_touch: str = "in"

    @classmethod
    def from_config(cls, court: Any, **overrides: float | str | None) -> "CourtGeometry":
        vals = {k: getattr(court, k, getattr(cls, k)) for k in ("line_width_mm", "ball_diameter_mm", "contact_radius_mm", "line_touch")}
        vals.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**vals)  # type: ignore[arg-type]


@dataclass
class Measurement:
    verdict: str  # IN | OUT | TOO_CLOSE_TO_CALL | NO_BOUNCE
    bounce: BounceFit | None
    bounces: list[BounceFit] = field(default_factory=list)  # every bounce measured, in time order
    reason: str | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    track_uv: np.ndarray | None = None  # (n, 2) the ball's track, for the report
    track_frames: np.ndarray | None = None
    margin_mm: float | None = None
    observations: Observations | None = None  # the centres the fits saw (a joint fit of several cameras reuses them)

    def to_json(self) -> dict[str, Any]:
        return {
            "verdict": self.verdict,
            "bounce": None if self.bounce is None else bounce_json(self.bounce),
            "bounces": [bounce_json(b) for b in self.bounces],
            "reason": self.reason,
            "timings_ms": {k: round(v, 2) for k, v in self.timings_ms.items()},
        }


def bounce_json(b: BounceFit) -> dict[str, Any]:
    return {
        "t_ns": int(b.t_ns),
        "frame": int(b.frame),
        "x_mm": round(b.x_mm, 2),
        "y_mm": round(b.y_mm, 2),
        "distance_to_line_mm": round(b.distance_to_line_mm, 2),
        "ci95_mm": [round(b.ci95_mm[0], 2), round(b.ci95_mm[1], 2)],
        "method": b.method,
    }


# --------------------------------------------------------------------------- stages
def _no_bounce(reason: str, timings: dict[str, float], **kw: Any) -> Measurement:
    log_event(log, "measure_no_bounce", reason=reason)
    return Measurement(verdict=NO_BOUNCE, bounce=None, reason=reason, timings_ms=timings, **kw)


def _bounces_in(track: Any, calibration: Calibration, params: BallisticParams) -> bool:
    obs = _observations(sorted(track.points, key=lambda p: p.t_ns))
    return bool(find_bounce_candidates(obs, calibration, params, max_rms_px=1.5))


def _choose_ball(tracks: list[Any], calibration: Calibration, params: BallisticParams, min_overlap: int = 10, looked_at: int = 4) -> tuple[Any, bool]:
    """The ball's track, and whether a second ball bounces over the same frames almost as well
    (then which bounce the operator means is not known). A track that no bounce on the court
    explains (a shadow, a shoe, junk strung together) is neither the ball nor a second ball."""
    bouncing = [t for t in tracks[:looked_at] if _bounces_in(t, calibration, params)]
    if not bouncing:
        return tracks[0], False
    main = bouncing[0]
    a = {p.frame for p in main.points}
    for other in bouncing[1:]:
        b = {p.frame for p in other.points}
        if len(a & b) >= min_overlap and other.score >= 0.6 * main.score:
            uv_a = np.array([[p.u, p.v] for p in main.points if p.frame in b])
            uv_b = np.array([[p.u, p.v] for p in other.points if p.frame in a])
            if len(uv_a) == len(uv_b) and np.median(np.hypot(*(uv_a - uv_b).T)) > 10.0:
                return main, True
    return main, False


# A centre the sphere fit could not refine counts this much. On the dev bounces, this weight alone
# (no radius term) gave a mean error of 2.86 mm, 0.5 gave 2.88, equal weights 2.99.
UNREFINED_WEIGHT = 0.3


def centre_sigma_px(radius_px: float, refined: bool | None) -> float:
    """The expected error (px RMS) of a refined track point's centre, from the 120 dev bounces
    (seeds 2040-2159, detector v5, DETECTOR_CENTRE_SHARE 0.5): 0.48 px on balls of 2.5-3.5 px
    radius, 0.52 on 3.5-5, 0.67 on 5-7 and 0.81 above (a near ball is faster, more blurred and more
    shaded); where the sphere fit failed and the detector's centre stayed, 2.1 px (about 50 of
    3000 points: the hard ones). Not refined at all: the detector's centre, ~15 % above."""
    sigma = 0.3 + 0.03 * max(float(radius_px), 0.0) ** 1.5
    if refined is None:
        return 1.15 * sigma
    return sigma if refined else sigma / UNREFINED_WEIGHT


CENTRE_SIGMA_REF_PX = centre_sigma_px(3.0, True)  # the weights are relative to a refined 3 px ball's centre


def centre_weights(points: Sequence[Any]) -> np.ndarray | None:
    """How much each point's centre counts in the bounce fit: the inverse of its expected error
    (centre_sigma_px), relative to a typical centre, so the fit's thresholds in pixels keep their
    meaning. None (all alike) for a track that was not refined: the detector's own centres.
    On the dev bounces the mean error went 2.99 -> 2.81 mm (median 2.10 -> 1.84); on the accuracy
    bench's held-out seeds 2.53 -> 2.40 mm, with none left unmeasured."""
    if not any(getattr(p, "refined", None) is not None for p in points):
        return None
    return np.array([CENTRE_SIGMA_REF_PX / centre_sigma_px(p.radius_px, p.refined) for p in points], float)


def _observations(points: Sequence[Any]) -> Observations:
    return Observations(
        frame=np.array([p.frame for p in points], int),
        t_ns=np.array([p.t_ns for p in points], np.int64),
        uv=np.array([[p.u, p.v] for p in points], float).reshape(-1, 2),
        radius_px=np.array([p.radius_px for p in points], float),
        weight=centre_weights(points),
    )


def _seen_at(obs: Observations, t_ns: int, frame_dt_ns: float, max_gap_frames: float = 3.0) -> bool:
    before = obs.t_ns[obs.t_ns <= t_ns]
    after = obs.t_ns[obs.t_ns > t_ns]
    if not len(before) or not len(after):
        return False
    return (after[0] - before[-1]) <= max_gap_frames * frame_dt_ns


def _implausible(fit: BounceFit, obs: Observations, calibration: Calibration, frame_dt: float) -> str | None:
    """Why this fit cannot be the bounce the camera saw, or None."""
    if not _seen_at(obs, fit.t_ns, frame_dt):
        return "ball_not_seen_at_bounce"
    w, h = calibration.image_size
    cuv = calibration.project(np.array([[fit.x_mm, fit.y_mm, 0.0]]))[0]
    if not (0 <= cuv[0] < w and 0 <= cuv[1] < h):
        return "ball_not_seen_at_bounce"
    if not calibration.covers(fit.x_mm, fit.y_mm):
        return "outside_calibrated_area"
    return None


LANDING_AGREE_FRAMES = 3.0  # a split this close to where a fitted arc meets the court again is that landing


def _between_landings(found: dict[int, BounceFit], splits: list[int], obs: Observations, calibration: Calibration,
                      params: BallisticParams, frame_dt_ns: float) -> dict[int, BounceFit]:
    """The bounces fitted again, each on the centres between its neighbouring landings. A low
    bounce lands again inside the fit's window (a ball leaving at 1.3 m/s is back 0.27 s later, 13
    frames); the first centres past that landing lie within a pixel or two of the first arc's
    continuation, pass the outlier rejection and bend the fit, and the second bounce's own window
    holds the first's arcs. A split counts as the landing only where a fitted arc meets the court
    near it (bounce.arc_span_s), so a split where the ball leaves the view bounds nothing. Where
    too little is left between two landings, the fit over the whole window stands."""
    half_ns = params.window_frames * frame_dt_ns
    agree_ns = LANDING_AGREE_FRAMES * frame_dt_ns
    t_split = [int((int(obs.t_ns[k]) + int(obs.t_ns[k + 1])) // 2) for k in splits]
    bounds: dict[int, list[int]] = {}  # split index -> [after this landing, before that one]

    def bound(i: int) -> list[int]:
        return bounds.setdefault(i, [-(2**62), 2**62])

    for i, f in found.items():
        before_s, after_s = arc_span_s(f.v_in_mm_s, f.v_out_mm_s)
        for j, tj in enumerate(t_split):
            d = tj - int(f.t_ns)
            if j != i and 0 < d < half_ns and abs(d - after_s * 1e9) < agree_ns:  # j: where i's ball lands again
                bound(i)[1], bound(j)[0] = min(bound(i)[1], tj), max(bound(j)[0], t_split[i])
            if j != i and -half_ns < d < 0 and abs(d - before_s * 1e9) < agree_ns:  # j: the landing before i
                bound(i)[0], bound(j)[1] = max(bound(i)[0], tj), min(bound(j)[1], t_split[i])
    out = dict(found)
    for i, (lo, hi) in bounds.items():
        try:
            out[i] = fit_bounce(obs, calibration, params, split_index=splits[i], bounds_ns=(lo, hi))
            log_event(log, "bounce_between_landings", t_ns=int(out[i].t_ns), y_mm=round(out[i].distance_to_line_mm, 2),
                      whole_window_mm=round(found[i].distance_to_line_mm, 2) if i in found else None)
        except BounceError:
            pass
    return out


def one_per_bounce(fits: Sequence[BounceFit], min_gap_ns: float) -> list[BounceFit]:
    """Fits in time order, one per bounce: two splits whose contacts lie closer than min_gap_ns
    are one bounce seen twice (no ball bounces twice within a frame or so); the surer one stays."""
    out: list[BounceFit] = []
    for f in sorted(fits, key=lambda f: f.sigma_mm):
        if all(abs(f.t_ns - g.t_ns) >= min_gap_ns for g in out):
            out.append(f)
    return sorted(out, key=lambda f: f.t_ns)


def measure_track(
    points: Sequence[Any],
    calibration: Calibration,
    court: CourtGeometry,
    method: str = "ballistic",
    params: BallisticParams | None = None,
    timings: dict[str, float] | None = None,
) -> Measurement:
    """Bounces and verdict from the ball's track (TrackPoint-like: frame, t_ns, u, v, radius_px)."""
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}", hint=f"use one of {', '.join(METHODS)}")
    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    obs = _observations(sorted(points, key=lambda p: p.t_ns))
    prm = params or BallisticParams(ball_radius_mm=court.ball_diameter_mm / 2.0)
    track_uv, track_frames = obs.uv, obs.frame
    if len(obs) < 2 * prm.min_side_frames:
        timings["fit"] = (time.perf_counter() - t0) * 1e3
        return _no_bounce("no_ball", timings, track_uv=track_uv, track_frames=track_frames)
    frame_dt = float(np.median(np.diff(obs.t_ns)))
    cands = find_bounce_candidates(obs, calibration, prm)
    found: dict[int, BounceFit] = {}
    last_error: BounceError | None = None
    for i, (k, _err) in enumerate(cands):
        try:
            if method == "ballistic":
                found[i] = fit_bounce(obs, calibration, prm, split_index=k)
            else:
                from appliance.analysis.begira2d import begira_fit

                found[i] = begira_fit(obs, calibration, prm.ball_radius_mm, split_index=k)
        except BounceError as exc:
            last_error = exc
    if method == "ballistic":
        found = _between_landings(found, [k for k, _ in cands], obs, calibration, prm, frame_dt)
    fits = [found[i] for i in sorted(found)]
    timings["fit"] = (time.perf_counter() - t0) * 1e3
    extra = {"track_uv": track_uv, "track_frames": track_frames}
    if not fits:
        gaps = np.diff(obs.t_ns) > 3 * frame_dt
        if last_error is not None and last_error.reason == "ball_not_seen_at_bounce" or np.any(gaps):
            return _no_bounce("ball_not_seen_at_bounce", timings, **extra)
        return _no_bounce(last_error.reason if last_error else "no_bounce", timings, **extra)
    fits = one_per_bounce(fits, 1.5 * frame_dt)
    # The call is on the last bounce. A vague fit late in the track (a split where the ball leaves
    # the view, its contact outside the view or the calibrated area) must not hide the real bounce
    # before it; a confident one is the operator's bounce, seen where it cannot be called.
    problems = [_implausible(f, obs, calibration, frame_dt) for f in fits]
    usable = [f for f, why in zip(fits, problems) if why is None]
    if problems[-1] is not None and (not usable or fits[-1].sigma_mm < CONFIDENT_SIGMA_MM):
        return _no_bounce(problems[-1], timings, bounces=fits, **extra)
    # a vague fit after a sure one is a split where the ball leaves the view, not a later bounce
    confident = [f for f in usable if f.sigma_mm < CONFIDENT_SIGMA_MM]
    last = (confident or usable)[-1]
    fits = usable
    t1 = time.perf_counter()
    v = decide(last.distance_to_line_mm, last.ci95_mm, court.line_width_mm, court.contact_radius_mm, court.line_touch)
    timings["verdict"] = (time.perf_counter() - t1) * 1e3
    log_event(log, "measured", verdict=v.call, distance_mm=round(last.distance_to_line_mm, 2), ci95=f"{last.ci95_mm[0]:.1f}..{last.ci95_mm[1]:.1f}", method=method)
    return Measurement(verdict=v.call, bounce=last, bounces=fits, reason=None, timings_ms=timings, margin_mm=v.margin_mm,
                       observations=obs, **extra)


def _detector(detector: Any, model_path: str | None, threads: int, centre_model_path: str | None = None) -> Any:
    """The detector given, or one of the models at model_path and centre_model_path (None: the
    shipped ones)."""
    if detector is not None:
        return detector
    from appliance.analysis.detector import BallDetector

    return BallDetector(model_path or None, threads=threads, centre_model_path=centre_model_path or None)


def measure_frames(
    frames: Sequence[np.ndarray],
    t_ns: Sequence[int],
    calibration: Calibration,
    court: CourtGeometry,
    method: str = "ballistic",
    detector: Any = None,
    params: BallisticParams | None = None,
    model_path: str | None = None,
    threads: int = 1,
    timings: dict[str, float] | None = None,
    exposure_us: float | Sequence[float] | None = None,
    refine_half_window: int | None = None,
    pool: Any = None,
) -> Measurement:
    """Gray frames (h, w) uint8 with their sensor times → Measurement. The ball's track gets the
    detector's centre network's second look (its `centre_net`, if it has one). `exposure_us` (one
    value, or one per frame as the recording index has it) turns on the sub-pixel refinement of the
    track (refine.refine_track); None leaves those centres. `refine_half_window` refines
    only the points within that many frames of the bounce (None: every point). `pool`
    (fitpool.FitPool) runs the refinement's fits on several cores (None: in this process)."""
    timings = {} if timings is None else timings
    if len(frames) == 0:
        return _no_bounce("no_frames", timings)
    h, w = frames[0].shape[:2]
    calibration.check_image_size(w, h)
    t0 = time.perf_counter()
    detector = _detector(detector, model_path, threads)
    detections = detector.detect(frames)
    timings["detect"] = (time.perf_counter() - t0) * 1e3
    return measure_detections(detections, t_ns, calibration, court, method, params, timings,
                              frames=frames, exposure_us=exposure_us,
                              refine_half_window=refine_half_window, pool=pool,
                              centre_net=getattr(detector, "centre_net", None))


def measure_detections(
    detections: list[list[Any]],
    t_ns: Sequence[int],
    calibration: Calibration,
    court: CourtGeometry,
    method: str = "ballistic",
    params: BallisticParams | None = None,
    timings: dict[str, float] | None = None,
    frames: Sequence[np.ndarray] | None = None,
    exposure_us: float | Sequence[float] | None = None,
    refine_half_window: int | None = None,
    pool: Any = None,
    centre_net: Any = None,
) -> Measurement:
    """measure_frames on the frames' detections. `centre_net` (centre.CentreNet) looks again at
    the ball's track in `frames` (None: the detections' centres stay)."""
    from appliance.analysis.tracker import TrackerParams, candidate_tracks

    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    w, h = calibration.image_size
    tracks = candidate_tracks(detections, list(t_ns), TrackerParams(image_size=(int(w), int(h))))
    timings["track"] = (time.perf_counter() - t0) * 1e3
    if not tracks:
        return _no_bounce("no_ball", timings)
    prm = params or BallisticParams(ball_radius_mm=court.ball_diameter_mm / 2.0)
    ball, two = _choose_ball(tracks, calibration, prm)
    if two:
        return _no_bounce("two_balls", timings)
    if frames is not None and centre_net is not None:
        from appliance.analysis.centre import look_again

        t1 = time.perf_counter()
        ball = dataclasses.replace(ball, points=look_again(frames, ball.points, centre_net))
        timings["centre"] = (time.perf_counter() - t1) * 1e3
    if frames is not None and exposure_us is not None:
        from appliance.analysis.refine import refinement

        K = np.asarray(calibration.K, float)
        t1 = time.perf_counter()
        work = refinement(frames, ball, exposure_us, float(K[0, 0]), (float(K[0, 2]), float(K[1, 2])),
                          half_window=refine_half_window, pool=pool, detector_share=DETECTOR_CENTRE_SHARE,
                          detector_share_no_light=DETECTOR_CENTRE_SHARE_NO_LIGHT, up_camera=calibration.R[:, 2])
        timings["refine"] = (time.perf_counter() - t1) * 1e3
        m = measure_track(work.track.points, calibration, court, method, params, timings)
        radii, blurs = _flight_geometry(m, ball, calibration, prm, exposure_us) if method == "ballistic" else ({}, {})
        if radii:
            # The points near the bounce once more with the radius and the blur the fitted flight
            # gives each frame: its own outline gives the radius to a few %, and a fixed radius a
            # few % off pulls a blurred, shaded ball's centre across its motion (the largest single
            # error of the centres on the renders); the blur from the track's neighbours is the
            # chord's, not the tangent's (docs/benchmarks.md). The first pass's fits and light
            # stand; the shadow is chosen again around the fitted contact, which the first pass
            # could only guess from the track's sharpest turn.
            t1 = time.perf_counter()
            assert m.bounce is not None  # _flight_geometry gives radii only for a called bounce
            again = work.again(radii, blurs, pool=pool, contact_frame=m.bounce.frame)
            timings["refine"] += (time.perf_counter() - t1) * 1e3
            first_fit_ms = timings.get("fit", 0.0)
            # the call's fit: its centres near the contact judged by refitting without each
            m2 = measure_track(again.points, calibration, court, method,
                               dataclasses.replace(prm, contact_outlier_refit=True), timings)
            timings["fit"] = timings.get("fit", 0.0) + first_fit_ms
            if m2.bounce is not None:
                return m2
        return m
    return measure_track(ball.points, calibration, court, method, params, timings)


def _flight_geometry(m: Measurement, track: Any, calibration: Calibration, prm: BallisticParams,
                     exposure_us: float | Sequence[float]) -> tuple[dict[int, float], dict[int, tuple[float, float]]]:
    """Frame → the ball's image radius, and its image travel over the exposure, on the called
    bounce's fitted flight, for the track's points within the fit's window of the contact; ({}, {})
    without a called bounce."""
    if m.bounce is None or m.observations is None or len(m.observations) < 2:
        return {}, {}
    half_ns = prm.window_frames * float(np.median(np.diff(m.observations.t_ns)))
    pts = [q for q in track.points if abs(q.t_ns - m.bounce.t_ns) <= half_ns]
    if not pts:
        return {}, {}
    t = [q.t_ns for q in pts]
    r = flight_radii_px(m.bounce, calibration, t, prm.ball_radius_mm)
    exposure_s = [float(exposure_us if np.ndim(exposure_us) == 0 else exposure_us[q.frame]) * 1e-6  # type: ignore[index, arg-type]
                  for q in pts]
    b = flight_blur_px(m.bounce, calibration, t, exposure_s, prm.ball_radius_mm)
    radii = {int(q.frame): float(x) for q, x in zip(pts, r) if np.isfinite(x)}
    blurs = {int(q.frame): (float(x[0]), float(x[1])) for q, x in zip(pts, b) if np.all(np.isfinite(x))}
    return radii, blurs


def measure_before_press(
    detections: list[list[Any]],
    t_ns: Sequence[int],
    calibration: Calibration,
    court: CourtGeometry,
    method: str,
    t_press_ns: int,
    timings: dict[str, float] | None = None,
    frames: Sequence[np.ndarray] | None = None,
    exposure_us: Sequence[float] | float | None = None,
    pool: Any = None,
    params: BallisticParams | None = None,
    centre_net: Any = None,
) -> Measurement:
    """measure_detections with the call on the last bounce before the press at `t_press_ns`.

    A trigger's window runs on after the press (to see the ball leave), and a rally's next bounce
    often falls in it; measured alone, the clip's last bounce would be that one, which the operator
    cannot have meant. Then the window is measured again up to that later contact (the points
    after it belong to another arc), reusing the detections."""
    timings = {} if timings is None else timings
    m = measure_detections(detections, t_ns, calibration, court, method, params, timings,
                           frames=frames, exposure_us=exposure_us, pool=pool, centre_net=centre_net)
    later = [b for b in m.bounces if b.t_ns > t_press_ns]
    if not later or (m.bounce is not None and m.bounce.t_ns <= t_press_ns):
        return m
    frame_ns = float(np.median(np.diff(t_ns))) if len(t_ns) > 1 else 20e6
    cut = int(np.searchsorted(np.asarray(t_ns, np.int64), later[0].t_ns - 0.5 * frame_ns))
    again: dict[str, float] = {}
    per_frame = exposure_us is not None and np.ndim(exposure_us) > 0
    m2 = measure_detections(detections[:cut], list(t_ns)[:cut], calibration, court, method, params, again,
                            frames=None if frames is None else frames[:cut],
                            exposure_us=list(exposure_us)[:cut] if per_frame else exposure_us, pool=pool,  # type: ignore[arg-type]
                            centre_net=centre_net)
    timings["remeasure"] = sum(again.values())
    if m2.bounce is None or m2.bounce.t_ns > t_press_ns:
        return m
    log_event(log, "call_on_bounce_before_press", frame=m2.bounce.frame, distance_mm=round(m2.bounce.distance_to_line_mm, 2),
              later_frame=later[0].frame, later_distance_mm=round(later[0].distance_to_line_mm, 2))
    m2.timings_ms = timings
    return m2


# --------------------------------------------------------------------------- clips
def _iter_clip(p: Path) -> Iterator[tuple[np.ndarray, int]]:
    """(gray frame, t_ns from the PTS) of a TS clip in decode order; a clip that breaks off after
    some frames ends there with a warning."""
    import av

    from appliance.recording.reader import DECODE_THREADS, luma

    n = 0
    try:
        with av.open(str(p)) as container:
            if not container.streams.video:
                raise ClipError(f"{p} has no video stream", hint="give a clip recorded by courtside")
            stream = container.streams.video[0]
            stream.thread_type = DECODE_THREADS  # as the recorder's reader: no frames held back
            tb = stream.time_base
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                # the Y plane is the gray image: no colour conversion (half the decode time)
                gray = luma(frame) if frame.format.name in ("yuv420p", "yuvj420p", "gray") else frame.to_ndarray(format="gray")
                n += 1
                yield gray, int(round(float(frame.pts * tb) * 1e9))
    except ClipError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        if not n:
            raise ClipError(f"cannot decode {p}: {exc}", hint="the file is not a playable video; cut the clip again") from exc
        log_event(log, "clip_truncated", path=str(p), frames=n, error=str(exc), level=logging.WARNING)
    if not n:
        raise ClipError(f"{p} holds no decodable frame", hint="the clip may be empty or corrupt; cut it again")


def _clip_path(path: str | Path) -> Path:
    p = Path(path)
    if not p.exists():
        raise ClipError(f"no clip at {p}", hint="give the path of a .ts clip (courtside clip cuts one)")
    return p


def _in_time_order(pairs: Sequence[tuple[np.ndarray, int]]) -> tuple[list[np.ndarray], np.ndarray]:
    order = np.argsort([t for _, t in pairs], kind="stable")
    return [pairs[i][0] for i in order], np.array([pairs[i][1] for i in order], np.int64)


def decode_clip(path: str | Path) -> tuple[list[np.ndarray], np.ndarray]:
    """Gray frames and their times (ns, from the PTS) of a TS clip."""
    return _in_time_order(list(_iter_clip(_clip_path(path))))


def measure_clip(
    path: str | Path,
    calibration: Calibration,
    court: CourtGeometry,
    method: str = "ballistic",
    detector: Any = None,
    params: BallisticParams | None = None,
    model_path: str | None = None,
    threads: int = 1,
    exposure_us: float | Sequence[float] | Callable[[np.ndarray], float | Sequence[float] | None] | None = None,
    pool: Any = None,
    press_ns: int | None = None,
    centre_model_path: str | None = None,
) -> tuple[Measurement, list[np.ndarray]]:
    """Decode and measure a clip; returns the measurement and the frames (for the report).
    `exposure_us` as measure_frames', or a function of the decoded frame times (ns) that gives
    them (the clip's index knows each frame's shutter, matched by time); `pool` as measure_frames'.
    `press_ns` (on the clip's own frame times): the call is on the last bounce before it, as the
    daemon calls a trigger's window (measure_before_press); None: on the clip's last bounce.
    `model_path`, `centre_model_path`: the detector's networks when no `detector` is given."""
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    p = _clip_path(path)
    detector = _detector(detector, model_path, threads, centre_model_path)
    pairs, detections = detect_while_decoding(_iter_clip(p), detector, lambda pair: pair[0], timings,
                                              check_first=lambda g: calibration.check_image_size(g.shape[1], g.shape[0]))
    frames, t_ns = _in_time_order(pairs)
    if np.any(np.diff([t for _, t in pairs]) < 0):  # decode order is not time order (B-frames): detect again in time order
        t1 = time.perf_counter()
        detections = detector.detect(frames)
        timings["detect"] = (time.perf_counter() - t1) * 1e3
    if callable(exposure_us):
        exposure_us = exposure_us(t_ns)
    centre_net = getattr(detector, "centre_net", None)
    if press_ns is None:
        m = measure_detections(detections, t_ns, calibration, court, method, params, timings,
                               frames=frames, exposure_us=exposure_us, pool=pool, centre_net=centre_net)
    else:
        m = measure_before_press(detections, t_ns, calibration, court, method, int(press_ns), timings,
                                 frames=frames, exposure_us=exposure_us, pool=pool, params=params, centre_net=centre_net)
    m.timings_ms["total"] = (time.perf_counter() - t0) * 1e3
    return m, frames
