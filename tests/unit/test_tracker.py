"""Tracker: the ball's trajectory survives bounces, gaps and distractors; distractors never win."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.analysis.detector import Detection
from appliance.analysis.tracker import Track, TrackerParams, candidate_tracks, track_ball
from appliance.errors import UsageError

FPS = 50.0


def ball_path(n: int, bounce_s: float = 1.2) -> tuple[np.ndarray, np.ndarray]:
    """Image-space flight: constant u speed, v under image 'gravity' with one bounce at v=600."""
    t = np.arange(n) / FPS
    u = 100.0 + 420.0 * t
    g, v0 = 900.0, 200.0
    vy0 = (600.0 - v0 - 0.5 * g * bounce_s**2) / bounce_s  # reach v=600 at bounce_s
    v = np.where(t <= bounce_s, v0 + vy0 * t + 0.5 * g * t**2, 0.0)
    vy_hit = vy0 + g * bounce_s
    ta = t - bounce_s
    v = np.where(t > bounce_s, 600.0 - 0.6 * vy_hit * ta + 0.5 * g * ta**2, v)
    return u, v


def scene(seed: int, n: int = 150, drop: int | None = 70, clutter: int = 2):
    rng = np.random.default_rng(seed)
    u, v = ball_path(n)
    frames = [i for i in range(n) if i != drop]  # a dropped frame leaves a gap in t_ns
    missed = set(rng.choice([i for i in frames if abs(i - 60) > 3], size=4, replace=False).tolist())
    dets: list[list[Detection]] = []
    t_ns: list[int] = []
    truth: dict[int, tuple[float, float]] = {}
    for k, i in enumerate(frames):
        row: list[Detection] = []
        if i not in missed:
            uu, vv = u[i] + rng.normal(0, 0.3), v[i] + rng.normal(0, 0.3)
            row.append(Detection(k, uu, vv, 6.0, float(rng.uniform(0.7, 1.0))))
            truth[k] = (u[i], v[i])
        row.append(Detection(k, 640.0 + rng.normal(0, 0.1), 610.0 + rng.normal(0, 0.1), 6.0, 0.95))  # still ball
        step = (i // 12) % 2  # a shoe: planted, then swinging forward
        row.append(Detection(k, 300.0 + 30 * (i // 24) + step * (i % 12) * 2.5, 650.0 + rng.normal(0, 1.0), 9.0, 0.6))
        for _ in range(rng.integers(0, clutter + 1)):
            row.append(Detection(k, float(rng.uniform(0, 1280)), float(rng.uniform(0, 720)), 5.0, float(rng.uniform(0.3, 0.8))))
        rng.shuffle(row)
        dets.append(row)
        t_ns.append(int(round(i * 1e9 / FPS)) + 10**12)
    return dets, t_ns, truth


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ball_track_chosen_through_bounce_and_gaps(seed: int) -> None:
    dets, t_ns, truth = scene(seed)
    track = track_ball(dets, t_ns)
    assert isinstance(track, Track)
    on_ball = [p for p in track.points if p.frame in truth and np.hypot(p.u - truth[p.frame][0], p.v - truth[p.frame][1]) < 2.0]
    assert len(on_ball) == len(track.points), "every point of the chosen track is the ball"
    assert len(track.points) >= 0.95 * len(truth)
    frames = {p.frame for p in track.points}
    bounce_k = 60  # frame 60 is t = 1.2 s (no frame dropped before it)
    assert {bounce_k - 1, bounce_k, bounce_k + 1, bounce_k + 2} <= frames, "bounce frames kept"
    assert all(b.t_ns > a.t_ns for a, b in zip(track.points, track.points[1:]))
    assert 0.5 < track.score <= 1.0


def test_still_ball_and_static_patch_are_not_candidates() -> None:
    n = 60
    dets = [[Detection(i, 640.0, 610.0, 6.0, 0.99), Detection(i, 100.0, 100.0, 4.0, 0.9)] for i in range(n)]
    t_ns = [i * 20_000_000 for i in range(n)]
    assert candidate_tracks(dets, t_ns) == []
    assert track_ball(dets, t_ns) is None


def test_short_flight_is_rejected_and_min_length_is_honoured() -> None:
    u, v = ball_path(150)
    t_ns = [i * 20_000_000 for i in range(150)]
    dets = [[Detection(i, u[i], v[i], 6.0, 0.9)] if 20 <= i < 28 else [] for i in range(150)]
    assert track_ball(dets, t_ns) is None  # 8 frames < 10
    assert track_ball(dets, t_ns, TrackerParams(min_length=6)) is not None


def test_erratic_candidates_do_not_form_a_track() -> None:
    rng = np.random.default_rng(7)
    t_ns = [i * 20_000_000 for i in range(100)]
    dets = [[Detection(i, float(rng.uniform(0, 1280)), float(rng.uniform(0, 720)), 5.0, 0.9) for _ in range(3)] for i in range(100)]
    assert track_ball(dets, t_ns) is None


def test_bad_timestamps_are_refused() -> None:
    with pytest.raises(UsageError):
        track_ball([[], []], [0])
    with pytest.raises(UsageError):
        track_ball([[], []], [5, 5])


def test_detector_and_tracker_on_a_rendered_bounce() -> None:
    """End to end on the product's world: the track through the bounce is the ball, frame by frame."""
    from appliance.analysis.detector import BallDetector
    from hw_mocks.presets import make_world

    world = make_world("begira", 1_000_700, seen_s=0.3)
    bounce = world.bounces(0, int(6e9))[0]
    times = [bounce.t_ns + (k - 20) * 20_000_000 for k in range(40)]
    frames = [world.render(t) for t in times]
    track = track_ball(BallDetector().detect(frames), times)
    assert track is not None
    truth = [world.frame_truth(t) for t in times]
    visible = [k for k, t in enumerate(truth) if t.visible and not t.occluded]
    # Every point on the ball (inside its disc; centre precision is the detector bench's business).
    for p in track.points:
        t = truth[p.frame]
        assert np.hypot(p.u - t.center_px[0], p.v - t.center_px[1]) < max(3.0, 0.6 * t.radius_px)
    assert len(track.points) >= 0.85 * len(visible)
    assert {19, 20, 21} <= {p.frame for p in track.points}  # the contact lies between frames 19 and 21


def test_a_ball_faster_than_160_px_per_frame_is_tracked() -> None:
    """Begira preset: a 30 m/s shot near the camera steps up to ~280 px between frames."""
    rng = np.random.default_rng(7)
    n = 14
    t = np.arange(n) / FPS
    u = 50.0 + 12500.0 * t  # 250 px per frame
    v = 100.0 + 4000.0 * t + 0.5 * 3000.0 * t**2
    dets = [[Detection(k, u[k] + rng.normal(0, 0.3), v[k] + rng.normal(0, 0.3), 8.0, 0.9),
             Detection(k, float(rng.uniform(0, 1280)), float(rng.uniform(0, 720)), 5.0, 0.5)] for k in range(n)]
    t_ns = [int(round(x * 1e9)) + 10**12 for x in t]
    track = track_ball(dets, t_ns)
    assert track is not None
    assert len(track.points) == n
    assert all(abs(p.u - u[p.frame]) < 2.0 and abs(p.v - v[p.frame]) < 2.0 for p in track.points)


def test_a_track_ends_where_the_ball_leaves_the_view() -> None:
    """Past the image border the fork would restart the motion on whatever is seen next."""
    rng = np.random.default_rng(8)
    n = 24
    t = np.arange(n) / FPS
    u = 900.0 + 6000.0 * t  # 120 px per frame: out of a 1280 px view after frame 3..4
    v = 300.0 + 800.0 * t
    dets: list[list[Detection]] = []
    for k in range(n):
        row = [Detection(k, u[k] + rng.normal(0, 0.3), v[k] + rng.normal(0, 0.3), 8.0, 0.9)] if u[k] < 1279 else []
        if k >= 4:  # a player's shoe at the border once the ball is gone
            row.append(Detection(k, 1272.0 - 2.0 * k, 380.0 + 1.5 * k + rng.normal(0, 0.3), 8.0, 0.9))
        dets.append(row)
    t_ns = [int(round(x * 1e9)) + 10**12 for x in t]
    free = [tr for tr in candidate_tracks(dets, t_ns, TrackerParams(min_length=3))]
    bound = candidate_tracks(dets, t_ns, TrackerParams(min_length=3, image_size=(1280, 720)))
    ball_frames = {k for k in range(n) if u[k] < 1279}

    def mixes(tr: Track) -> bool:
        fr = {p.frame for p in tr.points}
        return bool(fr & ball_frames) and bool(fr - ball_frames)

    assert any(mixes(tr) for tr in free), "without the view's size the ball's track runs on into the shoe"
    assert bound and not any(mixes(tr) for tr in bound)


@pytest.mark.parametrize("gap", [1, 2])
def test_a_blob_just_before_the_balls_first_detection_does_not_head_its_track(gap: int) -> None:
    """A seed pair's first point is never predicted, and a longer history outranks a shorter one
    with the same last points: a shoe one or two frames before the ball enters would head the track."""
    rng = np.random.default_rng(9)
    u, v = ball_path(60)
    first = 20  # the ball enters the view here
    dets: list[list[Detection]] = []
    for k in range(60):
        row = [Detection(k, u[k] + rng.normal(0, 0.3), v[k] + rng.normal(0, 0.3), 6.0, 0.9)] if k >= first else []
        if k == first - gap:
            row.append(Detection(k, u[first] - 90.0, v[first] + 50.0, 4.0, 0.8))  # a shoe 100 px away
        dets.append(row)
    t_ns = [int(round(k * 1e9 / FPS)) + 10**12 for k in range(60)]
    track = track_ball(dets, t_ns)
    assert track is not None
    assert track.points[0].frame == first
    assert all(abs(p.u - u[p.frame]) < 2.0 and abs(p.v - v[p.frame]) < 2.0 for p in track.points)
    # the check is the tracker's: with it off, the blob heads the track
    loose = track_ball(dets, t_ns, TrackerParams(head_error_factor=float("inf")))
    assert loose is not None and loose.points[0].frame == first - gap


def test_a_ball_slowing_at_the_start_of_its_track_keeps_its_first_point() -> None:
    """The head check allows the flight's own curvature and the detector's noise (fast balls near the camera too)."""
    rng = np.random.default_rng(10)
    for trial in range(20):
        n = 14
        t = np.arange(n) / FPS
        speed = rng.uniform(200.0, 13000.0)  # 4 to 260 px per frame
        slowing = rng.uniform(0.0, min(25000.0, speed / 0.3))  # px/s²: ~10 px a frame² near the camera
        u = 60.0 + speed * t - 0.5 * slowing * t**2
        v = 100.0 + 0.3 * speed * t + 0.5 * 3000.0 * t**2
        dets = [[Detection(k, u[k] + rng.normal(0, 0.5), v[k] + rng.normal(0, 0.5), 8.0, 0.9)] for k in range(n)]
        track = track_ball(dets, [int(round(x * 1e9)) + 10**12 for x in t])
        assert track is not None and track.points[0].frame == 0, (trial, speed)
