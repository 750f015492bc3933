"""refine_track: the moving lit-sphere fit recovers sub-pixel centres of blurred, shaded balls."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.analysis.refine import (OutlineGeometry, SphereFitParams, _blur_vectors, bounce_frame, estimate_light, fit_sphere,
                                      refine_track, refinement)
from appliance.analysis.tracker import Track, TrackPoint
from appliance.errors import UsageError

FRAME_DT_NS = 20_000_000


def shaded_clip(r: float = 4.0, vel_px: tuple[float, float] = (30.0, 3.0), blur_share: float = 0.2, n: int = 11,
                seed: int = 0, size: tuple[int, int] = (72, 400), shadow_at: int | None = None) -> tuple[list[np.ndarray], list[tuple[float, float]]]:
    """A Lambertian sphere lit from the upper left, its underside darker than the court, moving
    `vel_px` per frame and smeared over blur_share of it; 6× supersampled, 12 exposure steps."""
    rng = np.random.default_rng(seed)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    court = 70 + 12 * np.sin(xx / 9.0) + 8 * np.cos(yy / 6.0)
    ss, steps = 6, 12
    sub = (np.arange(-2 * ss, 2 * ss) + 0.5) / ss  # local supersampled window is cheaper than the frame
    light = np.array([-0.5, -0.8, 0.6])
    light /= np.linalg.norm(light)
    frames, truth = [], []
    for k in range(n):
        c = np.array([30.0 + vel_px[0] * k, 30.0 + vel_px[1] * k - 0.5 * k * k * 0.3])
        img = court.copy()
        if k == shadow_at:  # the ball touching the court: its shadow just below it, off to one side
            ell = ((xx - c[0] - 2.0) / (1.05 * r)) ** 2 + ((yy - c[1] - 1.0 * r) / (0.6 * r)) ** 2
            img *= 1.0 - 0.6 * np.clip((1.0 - np.sqrt(ell)) * 4.0 + 0.5, 0.0, 1.0)
        acc_a = np.zeros((h, w))
        acc_l = np.zeros((h, w))
        x0, y0 = int(c[0] - vel_px[0] * blur_share) - 8, int(c[1] - 10)
        x1, y1 = int(c[0] + vel_px[0] * blur_share) + 9, int(c[1] + 10)
        gy, gx = np.mgrid[y0 * ss : y1 * ss, x0 * ss : x1 * ss].astype(float)
        px, py = (gx + 0.5) / ss - 0.5, (gy + 0.5) / ss - 0.5
        for s in (np.arange(steps) + 0.5) / steps - 0.5:
            cc = c + s * blur_share * np.array(vel_px)
            nx, ny = (px - cc[0]) / r, (py - cc[1]) / r
            inside = nx * nx + ny * ny <= 1.0
            nz = np.sqrt(np.clip(1 - nx * nx - ny * ny, 0, None))
            lam = np.clip(nx * light[0] + ny * light[1] + nz * light[2], 0, None)
            L = 220.0 * (0.15 + 0.85 * lam)
            acc_a[y0:y1, x0:x1] += inside.reshape(y1 - y0, ss, x1 - x0, ss).mean(axis=(1, 3))
            acc_l[y0:y1, x0:x1] += (inside * L).reshape(y1 - y0, ss, x1 - x0, ss).mean(axis=(1, 3))
        a, lsum = acc_a / steps, acc_l / steps
        img = img * (1 - a) + lsum + rng.normal(0, 1.5, (h, w))
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
        truth.append((float(c[0]), float(c[1])))
    return frames, truth


def _track(truth: list[tuple[float, float]], r: float, seed: int, sigma_px: float = 0.8) -> Track:
    rng = np.random.default_rng(seed)
    pts = [TrackPoint(frame=k, t_ns=k * FRAME_DT_NS, u=u + rng.normal(0, sigma_px), v=v + rng.normal(0, sigma_px),
                      radius_px=r * 0.75, score=0.9) for k, (u, v) in enumerate(truth)]
    return Track(points=pts, score=0.9)


def _rmse(track: Track, truth: list[tuple[float, float]], frames: range) -> float:
    e = [np.hypot(p.u - truth[p.frame][0], p.v - truth[p.frame][1]) for p in track.points if p.frame in frames]
    return float(np.sqrt(np.mean(np.square(e))))


def test_refined_centres_of_a_blurred_shaded_ball_are_sub_pixel() -> None:
    frames, truth = shaded_clip(seed=1)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0  # the smear is 0.2 of a frame's travel
    before = _track(truth, 4.0, seed=2)
    after = refine_track(frames, before, exposure_us)
    inner = range(1, len(frames) - 1)
    assert _rmse(before, truth, inner) > 0.6
    # a strong clamped light leaves ~0.15 px towards it; the fits' stopping points move the whole
    # figure by ~0.01 px on float rounding alone (0.245 and 0.255 for end-point times taken from
    # the clock's origin or from the track's end, which differ by 1e-14 in the blur)
    assert _rmse(after, truth, inner) < 0.27
    radii = [p.radius_px for p in after.points]
    assert abs(float(np.median(radii)) - 4.0) < 0.4  # the start was 3 px
    # the same points with the exposure ignored (no blur in the model) are measurably worse
    unblurred = refine_track(frames, before, 0.0)
    assert _rmse(unblurred, truth, inner) > _rmse(after, truth, inner)


def test_the_shadow_that_meets_the_ball_at_the_contact_does_not_pull_its_centre() -> None:
    frames, truth = shaded_clip(seed=6, shadow_at=5, blur_share=0.0)
    u, v = truth[5]
    plain = fit_sphere(frames, 5, u + 0.6, v - 0.5, 4.0, (0.0, 0.0))
    shadowed = fit_sphere(frames, 5, u + 0.6, v - 0.5, 4.0, (0.0, 0.0), shadow=True)
    e_plain = np.hypot(plain.u - u, plain.v - v)
    e_shadow = np.hypot(shadowed.u - u, shadowed.v - v)
    assert shadowed.ok and e_shadow < 0.25 < e_plain
    assert shadowed.rms**2 < 0.95 * plain.rms**2  # what refine_track asks before it keeps it
    # a point with no shadow near it gains almost nothing from the shadow's parameters
    u6, v6 = truth[6]
    assert fit_sphere(frames, 6, u6, v6, 4.0, (0.0, 0.0), shadow=True).rms**2 > 0.95 * fit_sphere(frames, 6, u6, v6, 4.0, (0.0, 0.0)).rms**2


def test_the_clips_light_is_found_from_the_shading_of_its_balls() -> None:
    frames, truth = shaded_clip(seed=7, blur_share=0.0)
    fits = [(k, fit_sphere(frames, k, u, v, 4.0, (0.0, 0.0)), OutlineGeometry()) for k, (u, v) in enumerate(truth)][1:-1]
    light = estimate_light(frames, fits, SphereFitParams())
    # shaded_clip lights from the upper left and towards the viewer: in camera axes (x right,
    # y down, z away from the camera) that is (-0.5, -0.8, -0.6)
    want = np.array([-0.5, -0.8, -0.6]) / np.linalg.norm([-0.5, -0.8, -0.6])
    assert light is not None and float(light @ want) > np.cos(np.radians(12.0))
    # too few balls large enough to show their shading: no guess
    small = [(k, f.__class__(**{**f.__dict__, "radius_px": 2.0}), g) for k, f, g in fits]
    assert estimate_light(frames, small, SphereFitParams()) is None


@pytest.mark.parametrize("cut", [183, 181, 180])
def test_a_ball_cut_by_the_image_border_is_fitted_on_what_the_camera_saw(cut: int) -> None:
    frames, truth = shaded_clip(r=4.0, n=11, seed=3)
    u, v = truth[5]  # u = 180: the frame's right border at `cut` takes up to half of the ball
    cropped = [f[:, :cut] for f in frames]
    f = fit_sphere(cropped, 5, u + 0.6, v - 0.5, 4.0, (6.0, 0.6))
    # with the border's pixels replicated beyond it the centre was pulled 1.7-3.2 px
    assert f.ok and np.hypot(f.u - u, f.v - v) < 0.3, (f.u - u, f.v - v)


def test_a_fit_on_empty_court_keeps_the_detector_point() -> None:
    frames, truth = shaded_clip(seed=3)
    f = fit_sphere(frames, 5, 200.0, 60.0, 4.0, (6.0, 0.6))
    assert not f.ok
    track = Track([TrackPoint(5, 5 * FRAME_DT_NS, 380.0, 10.0, 3.0, 0.5), TrackPoint(6, 6 * FRAME_DT_NS, 390.0, 12.0, 3.0, 0.5)], 0.5)
    out = refine_track(frames, track, 4000.0)
    assert [(p.u, p.v) for p in out.points] == [(380.0, 10.0), (390.0, 12.0)]


def test_detector_share_blends_the_detectors_centre_into_each_refined_point() -> None:
    frames, truth = shaded_clip(seed=1)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0
    before = _track(truth, 4.0, seed=2)
    fit = refine_track(frames, before, exposure_us)
    blend = refine_track(frames, before, exposure_us, detector_share=0.25)
    for b, f, d in zip(blend.points, fit.points, before.points):
        if (f.u, f.v) == (d.u, d.v):  # not refined: the detector's point either way
            assert (b.u, b.v) == (d.u, d.v)
        else:
            assert b.u == pytest.approx(0.75 * f.u + 0.25 * d.u) and b.v == pytest.approx(0.75 * f.v + 0.25 * d.v)
            assert b.radius_px == f.radius_px
    assert refine_track(frames, before, exposure_us, detector_share=1.0).points[3].u == before.points[3].u
    # the clip's light is judged on these 4 px balls: the share without a light does not apply
    assert refine_track(frames, before, exposure_us, detector_share=0.25, detector_share_no_light=0.9).points == blend.points
    with pytest.raises(UsageError):
        refine_track(frames, before, exposure_us, detector_share=1.5)
    with pytest.raises(UsageError):
        refine_track(frames, before, exposure_us, detector_share_no_light=-0.1)


def test_where_the_balls_are_too_small_to_judge_the_light_the_other_share_blends() -> None:
    frames, truth = shaded_clip(r=2.5, seed=3)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0
    before = _track(truth, 2.5, seed=4)
    fit = refine_track(frames, before, exposure_us)
    blend = refine_track(frames, before, exposure_us, detector_share=0.1, detector_share_no_light=0.6)
    moved = 0
    for b, f, d in zip(blend.points, fit.points, before.points):
        if (f.u, f.v) != (d.u, d.v):
            moved += 1
            assert b.u == pytest.approx(0.4 * f.u + 0.6 * d.u) and b.v == pytest.approx(0.4 * f.v + 0.6 * d.v)
    assert moved >= 5


def test_per_frame_exposures_must_match_the_frames() -> None:
    frames, truth = shaded_clip(n=5, seed=4)
    with pytest.raises(UsageError):
        refine_track(frames, _track(truth, 4.0, seed=5), [2000.0] * 3)


def test_a_window_refines_only_the_points_around_the_given_frame() -> None:
    frames, truth = shaded_clip(seed=1)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0
    before = _track(truth, 4.0, seed=2)
    after = refine_track(frames, before, exposure_us, half_window=2, around_frame=5)
    moved = {p.frame for p, q in zip(before.points, after.points) if (p.u, p.v) != (q.u, q.v)}
    assert moved and moved <= set(range(3, 8))  # nothing outside 5 ± 2 is touched
    assert _rmse(after, truth, range(3, 8)) < 0.3 < _rmse(before, truth, range(3, 8))


def _v_track(bounce: int, n: int = 20, jump_frames: list[int] | None = None) -> Track:
    """Image track falling to a bounce at frame `bounce`, then rising: the velocity flips there."""
    pts = []
    for k in range(n):
        t = k - bounce
        v = 300.0 - 8.0 * abs(t) + 0.05 * t * t
        pts.append(TrackPoint(k, k * FRAME_DT_NS, 100.0 + 12.0 * k, v, 4.0, 0.9))
    return Track(points=pts, score=0.9, jump_frames=jump_frames or [])


def test_bounce_frame_is_where_the_motion_breaks() -> None:
    assert bounce_frame(_v_track(13)) == 13
    assert bounce_frame(_v_track(6)) == 6
    # the tracker's restart is taken when it lies inside the track (not at its last point)
    assert bounce_frame(_v_track(13, jump_frames=[12, 19])) == 12
    # a two-point track: one of its own frames
    frames, truth = shaded_clip(seed=1, n=5)
    short = Track(points=_track(truth, 4.0, seed=2).points[:2], score=0.9)
    assert bounce_frame(short) in (0, 1)


def test_radii_known_from_the_flight_replace_the_smoothed_ones() -> None:
    frames, truth = shaded_clip(seed=1)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0
    before = _track(truth, 4.0, seed=2)
    known = {k: 4.0 for k in range(2, 9)}
    after = refine_track(frames, before, exposure_us, radius_px=known)
    fixed = [p for p in after.points if p.frame in known and p.refined]
    assert len(fixed) >= 6 and all(p.radius_px == 4.0 for p in fixed)
    assert _rmse(after, truth, range(2, 9)) < 0.25
    # the points without a known radius keep the one smoothed along the track
    assert any(p.radius_px != 4.0 for p in after.points if p.frame not in known and p.refined)


def test_the_blur_at_a_tracks_ends_follows_its_curve() -> None:
    # u = 100 + 10 k + 2 k², v = 50 + 5 k: the chord to the next point is the velocity half a step
    # inwards (1.2 px of blur instead of 1.0 at the start); the tangent of the parabola is exact
    dt_s, exp_s = 0.02, 0.002
    pts = [TrackPoint(k, int(k * dt_s * 1e9), 100.0 + 10 * k + 2 * k * k, 50.0 + 5 * k, 3.0, 0.9) for k in range(5)]
    blurs = _blur_vectors(pts, [exp_s] * 5)
    for k in range(5):
        du = (10 + 4 * k) / dt_s * exp_s
        assert blurs[k][0] == pytest.approx(du, abs=1e-9) and blurs[k][1] == pytest.approx(0.5, abs=1e-9)
        assert blurs[k][2] is False
    # a bounce next to the end: its blur is left to the fit
    bent = pts[:2] + [TrackPoint(k, int(k * dt_s * 1e9), 100.0 + 10 * k, 50.0 - 5 * k, 3.0, 0.9) for k in range(2, 5)]
    assert _blur_vectors(bent, [exp_s] * 5)[0][2] is True


def test_blurs_known_from_the_flight_replace_the_neighbours_where_they_agree(monkeypatch) -> None:
    from appliance.analysis import refine

    frames, truth = shaded_clip(seed=1)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0  # 6 px of travel along u, 0.6 along v
    before = _track(truth, 4.0, seed=2)
    seen: dict[tuple[float, float], tuple[float, float]] = {}
    real = refine.fit_patch

    def spy(job):
        seen[(round(job.u0), round(job.v0))] = job.blur_uv
        return real(job)

    monkeypatch.setattr(refine, "fit_patch", spy)
    near = {4: (6.3, 0.4)}  # close to the neighbours' (~6, 0.6): taken
    far = {6: (25.0, 0.0)}  # a flight that misses this frame: the neighbours' blur stays
    after = refine_track(frames, before, exposure_us, blur_px={**near, **far})
    blur_of = {}
    for p in before.points:
        blur_of[p.frame] = [b for (u, v), b in seen.items() if abs(u - p.u) <= 3 and abs(v - p.v) <= 3]
    assert blur_of[4] and all(b == (6.3, 0.4) for b in blur_of[4])
    assert blur_of[6] and all(abs(b[0] - 6.0) < 1.5 for b in blur_of[6])
    assert _rmse(after, truth, range(1, len(frames) - 1)) < 0.25


def test_refining_again_fits_only_the_points_of_known_radius_with_the_first_passs_work(monkeypatch) -> None:
    from appliance.analysis import refine

    frames, truth = shaded_clip(seed=1)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0
    before = _track(truth, 4.0, seed=2)
    work = refinement(frames, before, exposure_us)
    assert work.track == refine_track(frames, before, exposure_us)
    jobs = []
    real = refine.fit_patch

    def spy(job):
        jobs.append(job)
        return real(job)

    monkeypatch.setattr(refine, "fit_patch", spy)
    monkeypatch.setattr(refine, "estimate_light", lambda *a, **k: pytest.fail("the light is searched again"))
    known = {k: 4.0 for k in range(2, 9)}
    again = work.again(known, {4: (6.3, 0.4)})
    # one fixed-radius fit per known point, no free-radius fit, the known blur where it agrees
    assert len(jobs) == len(known) and all(j.fix_radius and j.r0 == 4.0 for j in jobs)
    assert [j.blur_uv for j in jobs if abs(j.u0 - truth[4][0]) < 3] == [(6.3, 0.4)]
    assert all(p.radius_px == 4.0 and p.refined for p in again.points if p.frame in known)
    assert _rmse(again, truth, range(2, 9)) < 0.25
    # every other point is what the first refinement gave it
    assert [p for p in again.points if p.frame not in known] == [p for p in work.track.points if p.frame not in known]


def test_refining_again_retries_a_point_whose_free_radius_fit_failed_from_its_detection() -> None:
    """A free-radius fit fails where a wrong start radius lets the outline catch a painted line or
    the shadow (accuracy bench seed 1013: four points after the contact stayed the detector's,
    1.3-1.9 px off). With the flight's radius the second pass fits them from the detection."""
    import dataclasses

    frames, truth = shaded_clip(seed=1)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0
    before = _track(truth, 4.0, seed=2)
    work = refinement(frames, before, exposure_us)
    j = next(j for j, f in enumerate(work.first) if f is not None and 2 <= work.pts[work.sel[j]].frame <= 8)
    work.first[j] = dataclasses.replace(work.first[j], ok=False)  # as if its free-radius fit had failed
    k = work.sel[j]
    frame = work.pts[k].frame
    stayed = dataclasses.replace(work.pts[k], refined=False)
    work.track.points[k] = stayed  # what the first pass then leaves there
    p = next(p for p in work.again({frame: 4.0}).points if p.frame == frame)
    assert p.refined and p.radius_px == 4.0
    assert np.hypot(p.u - truth[frame][0], p.v - truth[frame][1]) < 0.3 < np.hypot(stayed.u - truth[frame][0], stayed.v - truth[frame][1])
    # without a known radius it stays as the first pass left it
    assert next(p for p in work.again({frame + 1: 4.0}).points if p.frame == frame) == stayed


def test_refining_again_chooses_the_shadow_around_the_fitted_contact() -> None:
    """The first pass tries the shadow only around the track's sharpest turn, which can miss the
    contact by a frame or two; the flight's contact frame says where the shadow meets the ball
    (accuracy bench seed 1193: the point after the contact, fitted without its shadow, 2.6 px off;
    0.24 px with it)."""
    frames, truth = shaded_clip(seed=6, shadow_at=7)
    exposure_us = 0.2 * FRAME_DT_NS / 1000.0
    work = refinement(frames, _track(truth, 4.0, seed=3), exposure_us)
    for k in work.low:  # as if the first pass had put the contact elsewhere
        work.low[k] = False
    known = {k: 4.0 for k in range(2, 10)}
    blind = work.again(known)
    seen = work.again(known, contact_frame=7)

    def err(track: Track, frame: int) -> float:
        p = next(p for p in track.points if p.frame == frame)
        return float(np.hypot(p.u - truth[frame][0], p.v - truth[frame][1]))

    assert err(seen, 7) < 0.25 < err(blind, 7)
    assert _rmse(seen, truth, range(2, 10)) < _rmse(blind, truth, range(2, 10))


def test_a_start_behind_the_ball_finds_its_centre_from_the_second_starts() -> None:
    """The fixed-radius fit has a second minimum about a blur length behind the ball, towards its
    lit side; a detection pulled there stays there (accuracy bench seed 1109: three points before
    the contact 2.6 px off, the call 11 mm off). Near the contact the final fit starts again along
    the blur, away from the lit side, and keeps the start that explains the pixels clearly better. Noise-free
    renders of that world, the points before the contact detected 2.5 px behind the ball."""
    from hw_mocks.presets import make_world

    world = make_world("begira", 1109, players=1, seen_s=0.08, noise=0.0)
    cam, bounce, period = world.camera, world.bounces()[0], int(1e9 / world.config.fps)
    t_ns = [bounce.t_ns + int((k - 0.63) * period) for k in range(-9, 10)]  # frame 10 holds the contact
    frames = [world.render(t) for t in t_ns]
    truth = [world.frame_truth(t) for t in t_ns]
    pts = []
    for i, (t, ft) in enumerate(zip(t_ns, truth)):
        u, v = ft.center_px
        if 6 <= i <= 9:
            d = np.subtract(truth[i + 1].center_px, truth[i - 1].center_px)
            u, v = np.array([u, v]) - 2.5 * d / np.linalg.norm(d)
        pts.append(TrackPoint(frame=i, t_ns=t, u=float(u), v=float(v), radius_px=ft.radius_px / 1.15, score=0.9))
    radii = {i: ft.radius_px for i, ft in enumerate(truth)}

    def errors(params: SphereFitParams) -> list[float]:
        work = refinement(frames, Track(points=pts, score=1.0), world.config.exposure_us, float(cam.K[0, 0]),
                          (float(cam.K[0, 2]), float(cam.K[1, 2])), params=params, up_camera=cam.R[:, 2])
        again = work.again(radii, contact_frame=10)
        return [float(np.hypot(p.u - truth[p.frame].center_px[0], p.v - truth[p.frame].center_px[1]))
                for p in again.points if p.frame in (7, 8)]

    assert min(errors(SphereFitParams(second_start_px=0.0))) > 2.0  # the false minimum
    assert max(errors(SphereFitParams())) < 0.2
