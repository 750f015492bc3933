"""Choose the ball among the detector's candidates: Kalman-filtered candidate trajectories.

Paper 000's scheme: every pair of nearby candidates in consecutive frames seeds a trajectory; a
Kalman filter (filterpy, constant acceleration in image space — gravity seen through a camera is
close to a constant image acceleration over a few frames) predicts the next position, gates the
candidates and bridges missed frames. A bounce breaks the motion model, so a trajectory whose gate
is empty forks a hypothesis that re-initialises the velocity on a candidate within reach; the
bounce frames are the ones the measurement needs most, so they must stay in the ball's track.
Trajectories of at least `min_length` measured frames with a small mean prediction error are
candidates; a candidate that never moves (a second ball lying still, a bright patch) is not the
ball. The ball is the candidate with the most well-predicted, high-scoring detections.
"""

from __future__ import annotations

import logging
import math
from functools import lru_cache
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.linalg import block_diag

from appliance.analysis.detector import Detection
from appliance.errors import UsageError
from appliance.log import log_event

log = logging.getLogger("courtside.analysis.tracker")


@dataclass
class TrackPoint:
    """One measured ball position; only frames with a detection appear (bridged gaps do not)."""

    frame: int
    t_ns: int
    u: float
    v: float
    radius_px: float
    score: float
    # refine.refine_track: True where the sphere fit moved the centre, False where it was tried and
    # failed (the detector's centre stays, and is less sure); None: not refined
    refined: bool | None = None


@dataclass
class Track:
    points: list[TrackPoint]
    score: float  # 0..1: mean detection score discounted by the mean prediction error
    jump_frames: list[int] = field(default_factory=list)  # frames where the motion model restarted (a bounce)


@dataclass(frozen=True)
class TrackerParams:
    min_length: int = 10  # measured frames (paper 000)
    max_pred_error_px: float = 5.0  # mean prediction error of an accepted trajectory (paper 000) ...
    error_step_px: float = 30.0  # ... in px while the step is shorter than this, in its share of the step beyond
    head_error_factor: float = 4.0  # a track's first point this many times max_pred_error_px off the next points' flight is not the ball
    max_gap_frames: int = 6  # frames bridged without a detection before a trajectory ends
    max_step_px: float = 320.0  # farthest an unknown-speed seed pair may be apart per frame (a 30 m/s
    # shot near the camera of the begira preset steps up to ~280 px at 50 fps)
    step_margin: float = 1.5  # a known trajectory reaches this × its own predicted step, if farther
    gate_sigma: float = 4.0  # Mahalanobis gate on the innovation
    gate_floor_px: float = 4.0  # gate never smaller than this (detector noise, model error)
    jump_factor: float = 1.5  # bounce fork: candidate within jump_factor × step of the prediction
    max_jumps: int = 3  # velocity re-initialisations allowed in one trajectory
    min_motion_px: float = 12.0  # a trajectory spanning less than this never moved: not the ball
    measurement_px: float = 0.5  # detector centre noise (1 σ)
    jerk_px_s3: float = 4.0e5  # process noise spectral density of the constant-acceleration model
    accel_std_px_s2: float = 20000.0  # prior on the image acceleration of a new trajectory (near the camera
    # a receding ball decelerates by ~10 px per frame² in the image)
    max_hypotheses: int = 64
    image_size: tuple[int, int] | None = None  # (w, h): a trajectory predicted out of the view ends there
    exit_margin_px: float = 8.0  # how far beyond the border the prediction may go (a ball half out)


@dataclass
class _Hyp:
    kf: KalmanFilter
    points: list[TrackPoint]
    errors: list[float] = field(default_factory=list)  # prediction error of each smooth update
    settled: bool = False  # the first update after a (re)start predicts from a guessed velocity
    last_frame: int = 0  # last frame with a measurement
    misses: int = 0
    jumps: int = 0
    alive: bool = True
    jump_frames: list[int] = field(default_factory=list)
    state_t_ns: int = 0  # the time the filter's state refers to (advances over bridged frames)

    def key(self) -> tuple[tuple[int, float, float], ...]:
        return tuple((p.frame, round(p.u, 1), round(p.v, 1)) for p in self.points[-3:])

    def rank(self, p: TrackerParams) -> float:
        return _rank(self.points, self.errors, self.jumps, p)


def _mean_error(errors: list[float]) -> float:
    """Mean prediction error without the worst tenth (a deflection, a detector slip)."""
    if not errors:
        return 0.0
    e = np.sort(np.asarray(errors))
    return float(np.mean(e[: max(1, int(math.ceil(0.9 * len(e))))]))


def _rank(points: list[TrackPoint], errors: list[float], jumps: int, p: TrackerParams) -> float:
    mean_err = _mean_error(errors) if errors else p.max_pred_error_px
    total = sum(pt.score for pt in points)
    return total * math.exp(-mean_err / (2.0 * p.max_pred_error_px)) * (0.97**jumps)


@lru_cache(maxsize=256)
def _transition(dt: float) -> np.ndarray:
    f1 = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    return block_diag(f1, f1)


@lru_cache(maxsize=256)
def _process_noise(dt: float, p: TrackerParams) -> np.ndarray:
    q = Q_discrete_white_noise(dim=3, dt=dt, var=p.jerk_px_s3 * 1.0)
    return block_diag(q, q)


def _new_filter(u: float, v: float, vu: float, vv: float, vel_std: float, p: TrackerParams) -> KalmanFilter:
    kf = KalmanFilter(dim_x=6, dim_z=2)
    kf.x = np.array([u, vu, 0.0, v, vv, 0.0])
    kf.H = np.array([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 1.0, 0, 0]])
    kf.R = np.eye(2) * p.measurement_px**2
    m2 = (2.0 * p.measurement_px) ** 2
    kf.P = np.diag([m2, vel_std**2, p.accel_std_px_s2**2, m2, vel_std**2, p.accel_std_px_s2**2])
    return kf


def _point(frame: int, t_ns: int, d: Detection) -> TrackPoint:
    return TrackPoint(frame=frame, t_ns=int(t_ns), u=d.u, v=d.v, radius_px=d.radius_px, score=d.score)


def _fork(h: _Hyp, frame: int, t_ns: int, d: Detection, p: TrackerParams) -> _Hyp:
    """A copy of `h` whose motion restarts at `d` (a bounce or a deflection)."""
    last = h.points[-1]
    dt = (t_ns - last.t_ns) * 1e-9
    vu = (d.u - last.u) / dt
    vv = (d.v - last.v) / dt
    speed = math.hypot(vu, vv)
    kf = _new_filter(d.u, d.v, vu, vv, max(0.5 * speed, 50.0), p)
    return _Hyp(kf, h.points + [_point(frame, t_ns, d)], list(h.errors), frame, 0, h.jumps + 1,
                jump_frames=h.jump_frames + [frame], state_t_ns=t_ns)


def _check(detections: list[list[Detection]], t_ns: Sequence[int]) -> None:
    if len(detections) != len(t_ns):
        raise UsageError(
            f"{len(detections)} frames of detections but {len(t_ns)} timestamps",
            hint="pass one timestamp per frame, in frame order",
        )
    if any(b <= a for a, b in zip(t_ns, t_ns[1:])):
        raise UsageError("frame timestamps are not increasing", hint="pass sensor timestamps in frame order")


def _run(detections: list[list[Detection]], t_ns: Sequence[int], p: TrackerParams) -> list[_Hyp]:
    """Every trajectory hypothesis that was ever formed (alive or ended)."""
    _check(detections, t_ns)
    active: list[_Hyp] = []
    ended: list[_Hyp] = []
    singles: list[tuple[int, Detection]] = []  # one-point seeds waiting for a partner
    for f, dets in enumerate(detections):
        t = int(t_ns[f])
        used = [False] * len(dets)
        nxt: list[_Hyp] = []
        for h in active:
            dt = round((t - h.state_t_ns) * 1e-9, 6)  # µs-rounded so F and Q are cached
            h.state_t_ns = t
            kf = h.kf
            kf.F = _transition(dt)
            kf.Q = _process_noise(dt, p)
            kf.predict()
            pred = kf.x[[0, 3]]
            if _left_view(pred, p):  # the ball flew out: whatever is seen next is something else
                h.alive = False
                ended.append(h)
                continue
            S = kf.H @ kf.P @ kf.H.T + kf.R
            S_inv = np.linalg.inv(S)
            best, best_d2 = -1, math.inf
            for i, d in enumerate(dets):
                r = np.array([d.u, d.v]) - pred
                d2 = float(r @ S_inv @ r)
                if (d2 < p.gate_sigma**2 or math.hypot(*r) < p.gate_floor_px) and d2 < best_d2:
                    best, best_d2 = i, d2
            if best >= 0:
                d = dets[best]
                if h.settled:
                    # in units of the step once it is long: near the camera a ball steps 150 px a
                    # frame and its image acceleration changes as fast (perspective), so a constant-
                    # acceleration prediction misses by tens of px on a clean track
                    step = math.hypot(d.u - h.points[-1].u, d.v - h.points[-1].v)
                    h.errors.append(float(math.hypot(d.u - pred[0], d.v - pred[1])) / max(1.0, step / p.error_step_px))
                h.settled = True
                kf.update(np.array([d.u, d.v]))
                h.points.append(_point(f, t, d))
                h.last_frame, h.misses = f, 0
                used[best] = True
                nxt.append(h)
                continue
            # Gate empty: fork on candidates a bounce could explain, and keep bridging.
            if h.jumps < p.max_jumps:
                last = h.points[-1]
                step = math.hypot(kf.x[1], kf.x[4]) * dt
                reach = max(p.jump_factor * step, 6.0 * p.gate_floor_px)
                # speed-adaptive: a fast ball's step may exceed the fixed seed limit
                max_step = max(p.max_step_px, p.step_margin * step)
                for i, d in enumerate(dets):
                    if (
                        math.hypot(d.u - pred[0], d.v - pred[1]) < reach
                        and math.hypot(d.u - last.u, d.v - last.v) < max_step * (f - h.last_frame)
                    ):
                        nxt.append(_fork(h, f, t, d, p))
                        used[i] = True
            h.misses += 1
            if h.misses > p.max_gap_frames:
                h.alive = False
                ended.append(h)
            else:
                nxt.append(h)
        # Pair waiting seeds with this frame's candidates that no trajectory took.
        still: list[tuple[int, Detection]] = []
        for f0, d0 in singles:
            gap = f - f0
            if gap > 2:  # seeds pair across at most one missed frame
                continue
            dt = (t - int(t_ns[f0])) * 1e-9
            for i, d in enumerate(dets):
                if used[i]:
                    continue
                dist = math.hypot(d.u - d0.u, d.v - d0.v)
                if dist < p.max_step_px * gap:
                    vu, vv = (d.u - d0.u) / dt, (d.v - d0.v) / dt
                    kf = _new_filter(d.u, d.v, vu, vv, max(0.5 * math.hypot(vu, vv), 50.0), p)
                    nxt.append(_Hyp(kf, [_point(f0, t_ns[f0], d0), _point(f, t, d)], [], f, state_t_ns=t))
            if gap < 2:
                still.append((f0, d0))
        singles = still + [(f, d) for i, d in enumerate(dets) if not used[i]]
        active = _prune(nxt, p, ended)
    return ended + active


def _left_view(pred: np.ndarray, p: TrackerParams) -> bool:
    if p.image_size is None:
        return False
    m = p.exit_margin_px
    return not (-m <= pred[0] <= p.image_size[0] - 1 + m and -m <= pred[1] <= p.image_size[1] - 1 + m)


def _prune(hyps: list[_Hyp], p: TrackerParams, ended: list[_Hyp]) -> list[_Hyp]:
    """Merge hypotheses that agree on their last three points; cap the number kept."""
    best: dict[tuple, _Hyp] = {}
    for h in hyps:
        k = h.key()
        other = best.get(k)
        if other is None or h.rank(p) > other.rank(p):
            best[k] = h
    kept = sorted(best.values(), key=lambda h: h.rank(p), reverse=True)
    for h in kept[p.max_hypotheses :]:
        ended.append(h)
    return kept[: p.max_hypotheses]


def _accept(h: _Hyp, p: TrackerParams) -> bool:
    if len(h.points) < p.min_length:
        return False
    if h.errors and _mean_error(h.errors) > p.max_pred_error_px:
        return False
    uv = np.array([(pt.u, pt.v) for pt in h.points])
    extent = float(np.hypot(*(uv.max(axis=0) - uv.min(axis=0))))
    return extent >= p.min_motion_px


def _head_strays(points: list[TrackPoint], jump_frames: list[int], p: TrackerParams) -> bool:
    """Whether the first point is off the flight of the next three. A seed pair's first point is
    never predicted (the filter starts from it), so a shoe or a clutter blob one or two frames before
    the ball's first detection can head its track, and wins the merge of hypotheses that agree on
    their last points because it adds a score. Judged as the tracker judges a prediction error: the
    quadratic through the next three points (their own times), in units of the step once it is long."""
    if len(points) < 5 or any(q.frame in jump_frames for q in points[1:4]):  # a bounce there: no model to judge by
        return False
    t = np.array([q.t_ns - points[1].t_ns for q in points[:4]], float) * 1e-9
    uv = np.array([(q.u, q.v) for q in points[1:4]])
    w = np.array([np.prod([(t[0] - t[j]) / (t[i] - t[j]) for j in range(1, 4) if j != i]) for i in range(1, 4)])
    guess = w @ uv
    per_frame = math.hypot(points[2].u - points[1].u, points[2].v - points[1].v) / (points[2].frame - points[1].frame)
    step = per_frame * (points[1].frame - points[0].frame)  # how far the ball moves to the first point's frame
    error = math.hypot(points[0].u - guess[0], points[0].v - guess[1]) / max(1.0, step / p.error_step_px)
    return error > p.head_error_factor * p.max_pred_error_px


def _track(h: _Hyp, p: TrackerParams) -> Track:
    points = list(h.points)
    while _head_strays(points, h.jump_frames, p) and len(points) > p.min_length:
        points.pop(0)
    mean_err = _mean_error(h.errors)
    mean_score = float(np.mean([pt.score for pt in points]))
    return Track(points=points, score=mean_score * math.exp(-mean_err / (2.0 * p.max_pred_error_px)),
                 jump_frames=list(h.jump_frames))


def candidate_tracks(
    detections: list[list[Detection]], t_ns: Sequence[int], params: TrackerParams | None = None
) -> list[Track]:
    """Accepted candidate trajectories, best first, without near-duplicates (for inspection)."""
    p = params or TrackerParams()
    hyps = [h for h in _run(detections, t_ns, p) if _accept(h, p)]
    hyps.sort(key=lambda h: h.rank(p), reverse=True)
    chosen: list[_Hyp] = []
    for h in hyps:
        pts = {(pt.frame, round(pt.u, 1), round(pt.v, 1)) for pt in h.points}
        if any(len(pts & {(q.frame, round(q.u, 1), round(q.v, 1)) for q in c.points}) > 0.5 * len(pts) for c in chosen):
            continue
        chosen.append(h)
    return [_track(h, p) for h in chosen]


def track_ball(
    detections: list[list[Detection]], t_ns: Sequence[int], params: TrackerParams | None = None
) -> Track | None:
    """The ball's trajectory among the candidates, or None when no trajectory qualifies."""
    tracks = candidate_tracks(detections, t_ns, params)
    n_det = sum(len(d) for d in detections)
    if not tracks:
        log_event(log, "track_none", frames=len(detections), detections=n_det)
        return None
    best = tracks[0]
    log_event(
        log,
        "track_chosen",
        frames=len(detections),
        detections=n_det,
        candidates=len(tracks),
        points=len(best.points),
        first=best.points[0].frame,
        last=best.points[-1].frame,
        score=round(best.score, 3),
    )
    return best
