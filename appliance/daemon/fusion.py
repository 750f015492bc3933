"""One call from the cameras that watch a line: each measured the bounce on its own.

Cameras that agree (their 95 % intervals overlap) are combined by inverse-variance weighting, which
narrows the interval; where the daemon could fit one flight to all their centres
(analysis.joint_fit), that fit makes the call instead (joint_call; call_cameras takes both steps,
for the daemon, `courtside measure` of several clips and the bench). Cameras that contradict each
other (disjoint intervals: at least one of them is wrong, and nothing here says which) are called
on the hull of their intervals, with the reason: IN or OUT only when the whole hull lies on one
side (whichever camera is right, the call is the same), TOO_CLOSE_TO_CALL when it straddles the
boundary — a wrong IN/OUT is worse than sending it to the umpire, and so is sending the umpire a
ball both cameras put 80 mm out. The distance they report is the narrower interval's camera's, or,
where a joint fit is on, the camera's whose track one shared flight bends least (believed).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from appliance.analysis.verdict import decide
from appliance.log import log_event

log = logging.getLogger("courtside.daemon.fusion")

Z95 = 1.959964
SAME_BOUNCE_NS = 60_000_000  # two cameras' contact times this close are the same bounce


@dataclass
class FusedCall:
    verdict: str
    distance_to_line_mm: float
    ci95_mm: tuple[float, float]
    cameras: list[str]  # the cameras the call rests on
    reason: str | None = None
    per_camera: dict[str, float] = field(default_factory=dict)


def _sigma(ci: Sequence[float]) -> float:
    return max((float(ci[1]) - float(ci[0])) / (2 * Z95), 1e-3)


def fuse(bounces: dict[str, dict[str, Any]], line_width_mm: float, contact_radius_mm: float,
         line_touch: str) -> FusedCall | None:
    """`bounces`: camera → measure.bounce_json(...) of the cameras that found a bounce."""
    if not bounces:
        return None
    ranked = sorted(bounces.items(), key=lambda kv: _sigma(kv[1]["ci95_mm"]))
    best_name, best = ranked[0]
    same = [(n, b) for n, b in ranked if abs(int(b["t_ns"]) - int(best["t_ns"])) <= SAME_BOUNCE_NS]
    dist = {n: float(b["distance_to_line_mm"]) for n, b in same}
    lo = [float(b["ci95_mm"][0]) for _, b in same]
    hi = [float(b["ci95_mm"][1]) for _, b in same]
    if max(lo) > min(hi):  # two intervals that do not meet: the cameras contradict each other
        text = ", ".join(f"{n} {dist[n]:+.0f} [{float(b['ci95_mm'][0]):+.0f}..{float(b['ci95_mm'][1]):+.0f}]"
                         for n, b in same)
        hull = (min(lo), max(hi))
        v = decide(dist[best_name], hull, line_width_mm, contact_radius_mm, line_touch)
        return FusedCall(v.call, dist[best_name], hull, [n for n, _ in same],
                         reason=f"cameras disagree: {text} mm", per_camera=dist)
    w = [1.0 / _sigma(b["ci95_mm"]) ** 2 for _, b in same]
    d = sum(wi * dist[n] for wi, (n, _) in zip(w, same)) / sum(w)
    half = Z95 / math.sqrt(sum(w))
    ci = (d - half, d + half)
    v = decide(d, ci, line_width_mm, contact_radius_mm, line_touch)
    return FusedCall(v.call, d, ci, [n for n, _ in same], per_camera=dist)


def joint_call(fit: Any, fused: FusedCall, line_width_mm: float, contact_radius_mm: float, line_touch: str) -> FusedCall:
    """The call of a bounce fitted to the centres of the cameras `fused` rests on (a BounceFit of
    analysis.joint): its distance and interval, the cameras' own distances kept beside it."""
    v = decide(fit.distance_to_line_mm, fit.ci95_mm, line_width_mm, contact_radius_mm, line_touch)
    return FusedCall(v.call, float(fit.distance_to_line_mm), (float(fit.ci95_mm[0]), float(fit.ci95_mm[1])),
                     list(fused.cameras), per_camera=dict(fused.per_camera))


@dataclass(frozen=True)
class CameraBounce:
    """One camera's measurement of the window (analysis.measure.Measurement) and its calibration."""

    name: str
    measurement: Any
    calibration: Any


def _views(cameras: Sequence[CameraBounce], fused: FusedCall) -> list[Any]:
    """The joint fit's views (analysis.joint.View) of the cameras `fused` rests on. Only ballistic
    fits have a flight to start from (paper 001's 2D method gives a contact point)."""
    from appliance.analysis.joint import View

    return [View(c.name, c.measurement.observations, c.calibration, c.measurement.bounce) for c in cameras
            if c.name in fused.cameras and c.measurement.bounce is not None and c.measurement.observations is not None
            and c.measurement.bounce.method == "ballistic"]


def joint_fit(cameras: Sequence[CameraBounce], fused: FusedCall, ball_radius_mm: float, sync_s: float,
              **log_fields: Any) -> tuple[Any, str | None]:
    """The bounce fitted to the centres of every camera `fused` rests on (analysis.joint), or None
    (one camera, cameras that contradict each other, or a joint fit that fails: the calls are then
    averaged), and why a joint fit of several cameras' bounces was refused."""
    from appliance.analysis.bounce import BallisticParams, BounceError
    from appliance.analysis.joint import fit_joint

    if len(fused.cameras) < 2:
        return None, None
    if fused.reason is not None:
        return None, "cameras_contradict"
    views = _views(cameras, fused)
    if len(views) < 2:
        return None, None
    try:
        return fit_joint(views, BallisticParams(ball_radius_mm=ball_radius_mm), sync_s=sync_s), None
    except BounceError as exc:
        log_event(log, "joint_fit_refused", logging.WARNING, reason=exc.reason, error=str(exc), **log_fields)
        return None, f"{exc.reason}: {exc.message}"
    except Exception as exc:  # a failure of the refinement must not cost the call: the average stands
        log.error("joint_fit_failed", exc_info=True, extra={k + "_": v for k, v in log_fields.items()})
        return None, f"joint_fit_failed: {exc}"


def believed(cameras: Sequence[CameraBounce], fused: FusedCall, line_width_mm: float, contact_radius_mm: float,
             line_touch: str, ball_radius_mm: float, sync_s: float, **log_fields: Any) -> FusedCall:
    """Cameras that contradict each other (fuse called them on their hull): the distance reported
    is the camera's whose track bends least when one flight is fitted to them all (joint.rms_growth:
    its residuals against that flight over its own). The wrong camera's contact is off in time or
    depth, so the shared flight, pulled between them, fits the right one's track better. The
    cameras contradicted on 7 of the rally rig's 480 phase draws and 5 of the two-camera bench's
    189 shots; this camera was the narrower interval's on 11 of the 12 and, on the 12th, mended a
    call 35.6 mm off (3.5 mm). It is a tie-break, not a proof (docs/benchmarks.md, rig_phases), so
    the verdict stays the hull's; `fused` is returned as it is where no such fit can be made."""
    from appliance.analysis.bounce import BallisticParams
    from appliance.analysis.joint import rms_growth

    views = _views(cameras, fused)
    if len(views) < 2:
        return fused
    try:
        growth = rms_growth(views, BallisticParams(ball_radius_mm=ball_radius_mm), sync_s=sync_s)
    except Exception:  # the fit is only a tie-breaker: without it the narrower interval's camera stands
        log.error("rms_growth_failed", exc_info=True, extra={k + "_": v for k, v in log_fields.items()})
        return fused
    name = min(growth, key=growth.__getitem__)
    d = fused.per_camera[name]
    v = decide(d, fused.ci95_mm, line_width_mm, contact_radius_mm, line_touch)
    text = ", ".join(f"{n} x{g:.2f}" for n, g in growth.items())
    log_event(log, "cameras_contradict", believed=name, growth=text, distance_mm=round(d, 2), **log_fields)
    return dataclasses.replace(fused, verdict=v.call, distance_to_line_mm=d,
                               reason=f"{fused.reason}; {name}'s track fits one flight best (residuals {text})")


def call_cameras(cameras: Sequence[CameraBounce], line_width_mm: float, contact_radius_mm: float, line_touch: str,
                 ball_radius_mm: float, sync_s: float | None, **log_fields: Any) -> tuple[FusedCall | None, Any, str | None]:
    """The line's call from its cameras' measurements: their bounces fused (fuse), then, given
    `sync_s` (None: no joint fit), one flight fitted to them all where it holds (joint_fit, joint_call).
    Returns the call (None: no camera found a bounce), the joint bounce or None, and why not."""
    from appliance.analysis.measure import bounce_json

    fused = fuse({c.name: bounce_json(c.measurement.bounce) for c in cameras if c.measurement.bounce is not None},
                 line_width_mm, contact_radius_mm, line_touch)
    if fused is None or sync_s is None:
        return fused, None, None
    joint, refused = joint_fit(cameras, fused, ball_radius_mm, sync_s, **log_fields)
    if joint is not None:
        fused = joint_call(joint, fused, line_width_mm, contact_radius_mm, line_touch)
    elif refused == "cameras_contradict":
        fused = believed(cameras, fused, line_width_mm, contact_radius_mm, line_touch, ball_radius_mm, sync_s, **log_fields)
    return fused, joint, refused


def shown_camera(measurements: Sequence[Any]) -> int | None:
    """The index of the most certain measurement (a bounce with the smallest sigma), whose frames
    the report and the replay show; None when none has a bounce. Entries may be None."""
    with_bounce = [i for i, m in enumerate(measurements) if m is not None and m.bounce is not None]
    return min(with_bounce, key=lambda i: measurements[i].bounce.sigma_mm) if with_bounce else None


def as_called(m: Any, joint: Any, fused: FusedCall | None) -> Any:
    """A camera's measurement carrying the call as announced, for its report: the joint bounce (at
    this camera's frame nearest the contact), or the averaged distance and interval of several
    cameras; one camera's own measurement is returned as it is."""
    if m.bounce is None or fused is None:
        return m
    if joint is not None:
        b = joint
        obs = m.observations
        if obs is not None and len(obs):
            b = dataclasses.replace(joint, frame=int(obs.frame[int(np.argmin(np.abs(obs.t_ns - joint.t_ns)))]))
    elif len(fused.cameras) > 1:
        b = dataclasses.replace(m.bounce, y_mm=fused.distance_to_line_mm, distance_to_line_mm=fused.distance_to_line_mm,
                                ci95_mm=fused.ci95_mm, method="average")
    else:
        return m
    return dataclasses.replace(m, bounce=b, verdict=fused.verdict)
