import dataclasses

import numpy as np
import pytest

from appliance.analysis.begira2d import begira_fit, split_by_velocity_angle
from appliance.analysis.bounce import (BallisticParams, BounceError, Observations, find_bounce_candidates, fit_bounce,
                                      flight_blur_px, flight_radii_px)
from synth_bounce import BALL_R, Shot, calibrated, centres, observe, random_shot, silhouette_px, true_camera

# ci_inflation 1: with white centre noise the linearised interval itself must be honest (the
# product's inflation covers the correlated errors of real detections)
PARAMS = BallisticParams(ball_radius_mm=BALL_R, ci_inflation=1.0)


@pytest.fixture(scope="module")
def cal():
    return calibrated(np.random.default_rng(11))


def test_ballistic_fit_is_accurate_and_its_interval_honest(cal):
    rng = np.random.default_rng(12)
    errors, z = [], []
    for _ in range(16):
        shot = random_shot(rng)
        fit = fit_bounce(observe(shot, rng, noise_px=0.3), cal, PARAMS)
        errors.append(fit.distance_to_line_mm - shot.y_mm)
        z.append(errors[-1] / fit.sigma_mm)
        assert fit.ci95_mm[0] < fit.distance_to_line_mm < fit.ci95_mm[1]
        assert abs(fit.x_mm - shot.x_mm) < 60.0
    e = np.abs(errors)
    # NOTES: 0.3 px centres give about 2 mm mean for a one-camera fit of this geometry
    assert e.mean() < 3.0 and e.max() < 10.0
    assert np.mean(np.abs(z) < 1.96) >= 0.75  # 16 draws: loose but not vacuous
    assert np.mean(np.abs(z) < 1.0) <= 0.95  # intervals not absurdly wide


def test_perfect_centres_leave_only_the_calibration_error(cal):
    rng = np.random.default_rng(13)
    shot = Shot(5000.0, 40.0, np.array([9000.0, -1500.0, -5000.0]), np.array([7200.0, -1200.0, 3000.0]))
    fit = fit_bounce(observe(shot, rng, noise_px=0.0), cal, PARAMS)
    assert abs(fit.distance_to_line_mm - 40.0) < 3.0
    assert fit.rms_px < 0.2
    assert fit.sigma_calib_mm > 0.0
    exact = fit_bounce(observe(shot, rng, noise_px=0.0), true_camera(), PARAMS)  # no calibration error at all
    assert abs(exact.distance_to_line_mm - 40.0) < 0.2
    assert abs(exact.t_ns - 5_000_000_000) < 50_000  # contact time within 50 µs


def test_ball_flying_at_the_camera_and_dropped_frames(cal):
    rng = np.random.default_rng(14)
    # Towards the camera (which is at x = -1500): the 2D track barely bends at the bounce.
    shot = Shot(6000.0, -60.0, np.array([-14000.0, 300.0, -4000.0]), np.array([-11000.0, 240.0, 2500.0]))
    obs = observe(shot, rng, noise_px=0.3, drop=(5, 9, 14, 17))
    fit = fit_bounce(obs, cal, PARAMS)
    assert abs(fit.distance_to_line_mm + 60.0) < 6.0


def test_outliers_are_rejected(cal):
    rng = np.random.default_rng(15)
    shot = Shot(4000.0, 10.0, np.array([8000.0, 2000.0, -5000.0]), np.array([6400.0, 1600.0, 3000.0]))
    obs = observe(shot, rng, noise_px=0.3)
    clean = fit_bounce(obs, cal, PARAMS)
    obs.uv[[3, 15]] += [[25.0, -18.0], [-30.0, 12.0]]  # a shoe, a reflection
    dirty = fit_bounce(obs, cal, PARAMS)
    assert sorted(dirty.outliers) == [int(obs.frame[3]), int(obs.frame[15])]
    assert abs(dirty.distance_to_line_mm - clean.distance_to_line_mm) < 1.5


def test_no_bounce_in_a_single_arc(cal):
    rng = np.random.default_rng(16)
    shot = Shot(4000.0, 0.0, np.array([8000.0, 0.0, -3000.0]), np.array([8000.0, 0.0, -3000.0]))
    obs = observe(shot, rng, noise_px=0.3)
    early = obs.subset(obs.t_ns < 5_000_000_000 - 20_000_000)  # only the descent, never touching
    assert find_bounce_candidates(early, cal, PARAMS) == []
    with pytest.raises(BounceError):
        fit_bounce(early, cal, PARAMS)


def test_two_bounces_are_both_found(cal):
    rng = np.random.default_rng(17)
    a = observe(Shot(2500.0, -50.0, np.array([7000.0, 0.0, -5000.0]), np.array([6000.0, 0.0, 4400.0])), rng, n_side=12)
    # the second bounce of the same ball, 0.9 s later
    v2 = np.array([6000.0, 0.0, -4400.0])
    b = observe(Shot(2500.0 + 6000.0 * 0.9 * 0 + 2500.0, 80.0, v2, v2 * np.array([0.9, 0.9, -0.5])), rng, n_side=12, t0_ns=5_900_000_000)
    obs = Observations(np.concatenate([a.frame, b.frame + 45]), np.concatenate([a.t_ns, b.t_ns]),
                       np.vstack([a.uv, b.uv]), np.concatenate([a.radius_px, b.radius_px]))
    cands = find_bounce_candidates(obs, cal, PARAMS)
    assert len(cands) == 2
    last = fit_bounce(obs, cal, PARAMS, split_index=cands[-1][0])
    assert abs(last.distance_to_line_mm - 80.0) < 6.0


def test_begira_baseline_finds_the_split_and_a_rough_distance(cal):
    rng = np.random.default_rng(18)
    shot = Shot(3000.0, 50.0, np.array([9000.0, -500.0, -6000.0]), np.array([7200.0, -400.0, 3600.0]))
    obs = observe(shot, rng, noise_px=0.2)
    t_s = (obs.t_ns - obs.t_ns[0]) * 1e-9
    assert split_by_velocity_angle(cal.undistort_px(obs.uv), t_s) in (11, 12)  # the contact lies between them
    fit = begira_fit(obs, cal, BALL_R)
    assert fit.method == "begira2d"
    assert abs(fit.distance_to_line_mm - 50.0) < 40.0  # paper 001's method: centimetre class
    assert fit.ci95_mm[0] < fit.ci95_mm[1]


def test_begira_contact_geometry_is_exact_for_a_ball_on_the_court():
    # eqs. 11-14 with the shift computed from the calibrated camera: a ball standing on the court,
    # seen through the true camera, maps back to the point under its centre.
    from appliance.analysis.begira2d import _contact_from_center_px, _silhouette_center, _silhouette_radius
    from appliance.analysis.calibration import Calibration

    cam = true_camera()
    pinhole = Calibration(cam.K, np.zeros(5), cam.rvec, cam.tvec, cam.image_size, 0.0, 0.0)
    for xy in ([1500.0, -120.0], [4500.0, 30.0], [8500.0, 180.0]):
        X = np.array([[xy[0], xy[1], BALL_R]])
        c = _contact_from_center_px(pinhole, _silhouette_center(pinhole, X, BALL_R), _silhouette_radius(pinhole, X, BALL_R), BALL_R)
        assert np.hypot(*(c - xy)) < 0.5


def test_begira_baseline_is_millimetre_class_on_clean_tracks(cal):
    # Paper 001 reports 4.3 mm mean; on these tracks with 0.2 px centres the median must be of that class.
    rng = np.random.default_rng(19)
    errors = []
    for _ in range(12):
        shot = random_shot(rng)
        errors.append(abs(begira_fit(observe(shot, rng, noise_px=0.2), cal, BALL_R).distance_to_line_mm - shot.y_mm))
    assert np.median(errors) < 6.0


def test_a_stray_detection_and_a_gap_do_not_hide_the_bounce(cal):
    rng = np.random.default_rng(20)
    shot = Shot(5000.0, 25.0, np.array([11000.0, 1500.0, -4500.0]), np.array([8800.0, 1200.0, 2700.0]))
    obs = observe(shot, rng, noise_px=0.3, n_side=16, drop=(2, 3, 4, 5, 6, 7))  # a gap early in the track
    obs.uv[13] += [40.0, -25.0]  # a shoe taken for the ball, three frames before the contact
    cands = find_bounce_candidates(obs, cal, PARAMS)
    assert len(cands) == 1
    fit = fit_bounce(obs, cal, PARAMS, split_index=cands[0][0])
    assert int(obs.frame[13]) in fit.outliers
    assert abs(fit.distance_to_line_mm - 25.0) < 6.0
    assert abs(fit.t_ns - 5_000_000_000) < 2_000_000


def test_a_ball_leaving_faster_than_it_came_is_no_bounce(cal):
    """Stray points at a window's end can bend the second arc into a launch no court gives."""
    rng = np.random.default_rng(21)
    v_in = np.array([9000.0, -1500.0, -2000.0])
    fine = fit_bounce(observe(Shot(5000.0, 40.0, v_in, np.array([7200.0, -1200.0, 1600.0])), rng), cal, PARAMS)
    assert abs(fine.distance_to_line_mm - 40.0) < 10.0
    for v_out in ([7200.0, -1200.0, 7000.0], [20000.0, -3000.0, 1600.0]):  # 3.5x up; 2.2x along
        with pytest.raises(BounceError) as exc:
            fit_bounce(observe(Shot(5000.0, 40.0, v_in, np.array(v_out)), rng), cal, PARAMS)
        assert "not physical" in str(exc.value)


def test_a_false_first_point_where_the_ball_enters_the_view_does_not_hide_the_bounce(cal):
    """As in the accuracy bench's seed 1144: the ball comes into the view five frames before the
    contact and the track starts on a false detection ~95 px off, inside the frames that seed the
    robust start. The start must not bend to it and throw out the true points of that side (it
    did: no bounce at all here, or a split four frames late)."""
    for vx in (9000.0, 14000.0, 20000.0):
        rng = np.random.default_rng(22)
        shot = Shot(5000.0, 130.0, np.array([vx, 1500.0, -4500.0]), np.array([0.8 * vx, 1200.0, 2700.0]))
        full = observe(shot, rng, noise_px=0.3, n_side=16)
        obs = full.subset(np.arange(11, len(full)))  # five frames before the contact
        obs.uv[0] += [-77.0, -56.0]  # the track's first point is something else
        clean = fit_bounce(obs.subset(np.arange(1, len(obs))), cal, PARAMS)
        cands = find_bounce_candidates(obs, cal, PARAMS)
        assert [k for k, _ in cands] == [4], vx
        fit = fit_bounce(obs, cal, PARAMS, split_index=cands[0][0])
        assert int(obs.frame[0]) in fit.outliers
        assert abs(fit.distance_to_line_mm - clean.distance_to_line_mm) < 1.0
        assert abs(fit.distance_to_line_mm - 130.0) < 6.0


def test_a_wrong_centre_at_the_contact_is_dropped_and_a_true_one_is_kept(cal):
    """A centre next to the contact pulls the contact point hardest, and the fit bends to it so
    far that its own residual looks ordinary (the plain rejection keeps it). Where ball and
    shadow merge, or the ball sits on a painted line's edge, such a centre is 1-2 px off: the
    studentized residual finds it. True centres near the contact must stay in."""
    rng = np.random.default_rng(23)
    shot = Shot(4000.0, 10.0, np.array([8000.0, 2000.0, -5000.0]), np.array([6400.0, 1600.0, 3000.0]))
    obs = observe(shot, rng, noise_px=0.2)
    clean = fit_bounce(obs, cal, PARAMS)
    assert clean.outliers == []
    j = int(np.argmin(np.abs(obs.t_ns - 5_000_000_000)))  # the frame nearest the contact
    at = np.array([[shot.x_mm, shot.y_mm, BALL_R], [shot.x_mm, shot.y_mm + 10.0, BALL_R]])
    across = np.diff(silhouette_px(true_camera(), at), axis=0)[0]  # the image's way across the line
    obs.uv[j] += 1.6 * across / np.linalg.norm(across)
    blind = fit_bounce(obs, cal, dataclasses.replace(PARAMS, contact_outlier_t=0.0))
    fit = fit_bounce(obs, cal, PARAMS)
    assert blind.outliers == []  # what the plain rejection does with it
    assert fit.outliers == [int(obs.frame[j])]
    assert abs(blind.distance_to_line_mm - clean.distance_to_line_mm) > 0.8  # 1.6 px moves the call ~1 mm
    assert abs(fit.distance_to_line_mm - clean.distance_to_line_mm) < 0.2

    extra, rng = 0, np.random.default_rng(12)
    for _ in range(16):  # the shots of the first test, white noise only: a drop here is a false one
        obs = observe(random_shot(rng), rng, noise_px=0.3)
        blind = fit_bounce(obs, cal, dataclasses.replace(PARAMS, contact_outlier_t=0.0))
        extra += len(fit_bounce(obs, cal, PARAMS).outliers) - len(blind.outliers)
    assert extra <= 1  # a threshold of 2 drops 5 true centres here


def test_the_fitted_flight_gives_the_balls_image_radius_in_every_frame(cal):
    # what measure's second refinement fixes each frame's radius to: the on-axis image radius
    # f·tan(asin(R/D)) of the ball where the flight puts it, at that frame's own time
    rng = np.random.default_rng(21)
    cam = true_camera()
    for _ in range(6):
        shot = random_shot(rng)
        obs = observe(shot, rng, noise_px=0.3)
        fit = fit_bounce(obs, cal, PARAMS)
        t_s = (obs.t_ns - fit.t_ns) * 1e-9  # the shot's own clock starts at its contact
        D = np.linalg.norm(centres(shot, t_s) @ cam.R.T + cam.tvec, axis=1)
        want = cam.K[0, 0] * np.tan(np.arcsin(BALL_R / D))
        got = flight_radii_px(fit, cal, obs.t_ns, BALL_R)
        # the fitted contact is a few ms and mm off the true one, the calibration 0.5 px clicks
        assert np.all(np.abs(got / want - 1.0) < 0.01), np.max(np.abs(got / want - 1.0))
    # a flight whose contact lies behind the camera has no radius there
    ahead = cam.R[2]  # the camera's optical axis in court axes
    behind = cam.camera_center_mm - 4000.0 * ahead / np.linalg.norm(ahead[:2])
    back = dataclasses.replace(fit, x_mm=float(behind[0]), y_mm=float(behind[1]))
    assert ((np.array([behind[0], behind[1], BALL_R]) - cam.camera_center_mm) @ ahead) < 0
    assert np.isnan(flight_radii_px(back, cal, [fit.t_ns], BALL_R)).all()


def test_the_fitted_flight_gives_the_balls_travel_over_each_exposure(cal):
    rng = np.random.default_rng(21)  # six shots the fit finds (not every random shot bounces in view)
    cam = true_camera()
    exp_s = 0.002
    for _ in range(6):
        shot = random_shot(rng)
        obs = observe(shot, rng, noise_px=0.3)
        fit = fit_bounce(obs, cal, PARAMS)
        t_s = (obs.t_ns - fit.t_ns) * 1e-9
        got = flight_blur_px(fit, cal, obs.t_ns, [exp_s] * len(obs), BALL_R)
        ends = [cam.project(centres(shot, t_s + d)) for d in (-exp_s / 2, exp_s / 2)]
        want = ends[1] - ends[0]
        far = np.abs(t_s) > exp_s  # the exposures that do not span the contact
        assert np.all(np.isfinite(got[far]))
        err = np.linalg.norm(got[far] - want[far], axis=1)
        assert np.all(err < 0.02 * np.linalg.norm(want[far], axis=1) + 0.05), err.max()
    # an exposure spanning the contact has a bent streak: no straight travel for it
    assert np.isnan(flight_blur_px(fit, cal, [fit.t_ns + 200_000], [exp_s], BALL_R)).all()


def test_a_stray_centre_that_decides_the_contact_is_found_by_refitting_without_it():
    """Held-out seed 1193 at 1/4000 s: the ball leaves the view five frames after the contact and
    the first of those five centres is 3 px off (the centres measure gave the call's fit, stored
    with its calibration). Its leverage is near 1, so the linearised studentized residual calls it
    ordinary (t 3.4) and the call is 38 mm off; refitting without it (t 6.0) drops it, and the call comes within 14 mm."""
    import json
    from pathlib import Path

    from appliance.analysis.calibration import calibration_from_json

    doc = json.loads((Path(__file__).parent / "data" / "seed1193_4000_centres.json").read_text())
    obs = Observations(np.array(doc["frame"]), np.array(doc["t_ns"], np.int64), np.array(doc["uv"], float),
                       np.array(doc["radius_px"], float), None if doc["weight"] is None else np.array(doc["weight"], float))
    cal = calibration_from_json(doc["calibration"])
    prm = BallisticParams(ball_radius_mm=doc["ball_radius_mm"])
    truth = doc["truth_distance_to_line_mm"]
    stray = int(obs.frame[np.flatnonzero(obs.t_ns > doc["truth_t_ns"])[0]])  # the first centre after the contact
    linear = fit_bounce(obs, cal, prm)
    refit = fit_bounce(obs, cal, dataclasses.replace(prm, contact_outlier_refit=True))
    assert stray not in linear.outliers and abs(linear.distance_to_line_mm - truth) > 30.0
    assert stray in refit.outliers and abs(refit.distance_to_line_mm - truth) < 20.0



def test_a_low_bounce_is_fitted_on_the_centres_before_it_lands_again(cal):
    """A ball leaving the court at 1.3 m/s is back on it 0.265 s later, inside the fit's 18-frame
    window. The first centres after that landing lie within a pixel or two of the first arc's
    continuation, pass the outlier rejection and bend the fit; bounded by the landing they do not."""
    shot = Shot(5000.0, 85.0, np.array([-19600.0, -6400.0, -2300.0]), np.array([-18600.0, -6000.0, 1300.0]))
    eye = (12000.0, 2500.0, 3000.0)
    obs = observe(shot, np.random.default_rng(21), noise_px=0.0, n_side=9, n_after=20, eye=eye, land_again=True)
    landing_ns = 5_000_000_000 + int(2 * 1300.0 / 9806.65 * 1e9)
    whole = fit_bounce(obs, true_camera(eye), PARAMS, split_index=8)
    bounded = fit_bounce(obs, true_camera(eye), PARAMS, split_index=8, bounds_ns=(0, landing_ns))
    assert abs(bounded.distance_to_line_mm - 85.0) < 0.05 and bounded.n_out in (12, 13)
    assert bounded.bounds_ns == (0, landing_ns) and whole.bounds_ns is None  # the joint fit cuts there too
    assert abs(whole.distance_to_line_mm - 85.0) > 1.0  # this draw's phase: bent by 2.8 mm
    with pytest.raises(BounceError):  # nothing left on one side
        fit_bounce(obs, true_camera(eye), PARAMS, split_index=8, bounds_ns=(0, 5_010_000_000))


def test_the_measurement_bounds_each_bounce_by_the_next_one_where_its_arc_lands():
    from appliance.analysis.measure import CourtGeometry, measure_track
    from appliance.analysis.tracker import TrackPoint

    shot = Shot(5000.0, 85.0, np.array([-19600.0, -6400.0, -2300.0]), np.array([-18600.0, -6000.0, 1300.0]))
    eye = (12000.0, 2500.0, 3000.0)
    court = CourtGeometry(line_width_mm=50.0, ball_diameter_mm=2 * BALL_R, contact_radius_mm=12.0, line_touch="in")
    for seed in (21, 23, 27, 28):  # draws whose whole-window fit is bent by 2.3-3.2 mm
        obs = observe(shot, np.random.default_rng(seed), noise_px=0.0, n_side=9, n_after=20, eye=eye, land_again=True)
        pts = [TrackPoint(int(f), int(t), float(u), float(v), float(r), 0.9) for f, t, (u, v), r in
               zip(obs.frame, obs.t_ns, obs.uv, obs.radius_px)]
        m = measure_track(pts, true_camera(eye), court, "ballistic", PARAMS)
        first = min(m.bounces, key=lambda b: abs(b.t_ns - 5_000_000_000))
        assert len(m.bounces) == 2 and abs(first.t_ns - 5_000_000_000) < 1_000_000
        assert abs(first.distance_to_line_mm - 85.0) < 0.1, seed


