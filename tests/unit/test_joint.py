import dataclasses

import numpy as np
import pytest

from appliance.analysis.bounce import BallisticParams, BounceError, fit_bounce
from appliance.analysis.joint import JointError, View, fit_joint
from appliance.analysis.measure import bounce_json
from appliance.daemon.fusion import fuse
from synth_bounce import BALL_R, OTHER_END, Shot, calibrated, observe, random_shot, true_camera

PARAMS = BallisticParams(ball_radius_mm=BALL_R, ci_inflation=1.0)  # white noise: the interval alone must hold


@pytest.fixture(scope="module")
def cals():
    return calibrated(np.random.default_rng(21)), calibrated(np.random.default_rng(22), OTHER_END)


def _view(name, shot, rng, cal, eye, noise_px=0.3, offset_ns=0):
    """Camera `name` at `eye` (calibrated as `cal`) measuring the shot alone."""
    obs = observe(shot, rng, noise_px=noise_px, eye=eye, clock_offset_ns=offset_ns)
    return View(name, obs, cal, fit_bounce(obs, cal, PARAMS))


def _views(shot, rng, cals, noise_px=0.3, offset_ns=0):
    return [_view("a", shot, rng, cals[0], None, noise_px), _view("b", shot, rng, cals[1], OTHER_END, noise_px, offset_ns)]


def test_one_flight_through_both_cameras_beats_averaging_their_calls(cals):
    rng = np.random.default_rng(23)
    e_avg, e_joint, inside = [], [], []
    while len(e_joint) < 24:
        shot = random_shot(rng)
        try:
            views = _views(shot, rng, cals)
        except BounceError:  # a camera that cannot measure the shot alone takes no part in a joint fit
            continue
        avg = fuse({v.name: bounce_json(v.fit) for v in views}, 50.0, 12.0, "in")
        joint = fit_joint(views, PARAMS)
        assert joint.method == "joint" and joint.n_in + joint.n_out > max(v.fit.n_in + v.fit.n_out for v in views)
        e_avg.append(avg.distance_to_line_mm - shot.y_mm)
        e_joint.append(joint.distance_to_line_mm - shot.y_mm)
        inside.append(joint.ci95_mm[0] <= shot.y_mm <= joint.ci95_mm[1])
    rms_avg, rms_joint = np.sqrt(np.mean(np.square(e_avg))), np.sqrt(np.mean(np.square(e_joint)))
    # the linearised information of this geometry says ~0.6-0.75 of the averaged calls' error
    assert rms_joint < 0.85 * rms_avg, (rms_joint, rms_avg)
    assert np.mean(inside) >= 0.8


def test_exact_centres_give_the_exact_bounce_despite_a_clock_offset():
    cams = true_camera(), true_camera(OTHER_END)  # no calibration error: only the offset could move it
    rng = np.random.default_rng(24)
    shot = Shot(5200.0, -35.0, np.array([12000.0, 1500.0, -5500.0]), np.array([9600.0, 1200.0, 3300.0]))
    for offset_ns in (0, 600_000):  # camera b's clock 0.6 ms ahead: inside the 1 ms prior
        fit = fit_joint(_views(shot, rng, cams, noise_px=0.0, offset_ns=offset_ns), PARAMS)
        assert abs(fit.distance_to_line_mm - shot.y_mm) < 0.5
        assert abs(fit.t_ns - 5_000_000_000) < 100_000


def test_cameras_that_do_not_see_one_flight_are_refused(cals):
    rng = np.random.default_rng(25)
    shot = Shot(5200.0, -35.0, np.array([12000.0, 1500.0, -5500.0]), np.array([9600.0, 1200.0, 3300.0]))
    views = _views(shot, rng, cals, offset_ns=25_000_000)  # b's clock more than a frame off
    with pytest.raises(JointError) as exc:
        fit_joint(views, PARAMS)
    assert exc.value.reason == "cameras_disagree" and "clocks" in (exc.value.hint or "")
    with pytest.raises(JointError):
        fit_joint(views[:1], PARAMS)


def _cameras(views):
    from appliance.analysis.measure import Measurement
    from appliance.daemon.fusion import CameraBounce

    return [CameraBounce(v.name, Measurement("IN", v.fit, observations=v.obs), v.cal) for v in views]


def test_the_daemon_calls_two_cameras_from_their_joint_flight_and_says_why_not(cals):
    from appliance.daemon.fusion import as_called, call_cameras, joint_call, joint_fit

    shot = Shot(5200.0, 30.0, np.array([12000.0, 1500.0, -5500.0]), np.array([9600.0, 1200.0, 3300.0]))
    views = _views(shot, np.random.default_rng(26), cals)
    cams = _cameras(views)
    fused = fuse({v.name: bounce_json(v.fit) for v in views}, 50.0, 12.0, "in")
    joint, why = joint_fit(cams, fused, BALL_R, 0.001, id=1)
    assert joint is not None and why is None and joint.method == "joint"
    call = joint_call(joint, fused, 50.0, 12.0, "in")
    assert call.distance_to_line_mm == joint.distance_to_line_mm and call.cameras == fused.cameras
    assert call.per_camera == fused.per_camera  # each camera's own distance stays in the event
    # the daemon's and the CLI's one step: fuse, then the joint fit where it is on
    again, joint_again, why_not = call_cameras(cams, 50.0, 12.0, "in", BALL_R, 0.001)
    assert again == call and why_not is None and joint_again.ci95_mm == joint.ci95_mm
    assert call_cameras(cams, 50.0, 12.0, "in", BALL_R, None) == (fused, None, None)  # analysis.joint_fit = false
    assert abs(joint.distance_to_line_mm - shot.y_mm) < 15.0
    # the report shows the call as announced, on the shown camera's frame nearest the contact
    b_cam = cams[1].measurement
    shown = as_called(b_cam, joint, call)
    assert shown.verdict == call.verdict and shown.bounce.method == "joint"
    assert shown.bounce.distance_to_line_mm == joint.distance_to_line_mm
    frames = list(b_cam.observations.frame)
    assert abs(int(b_cam.observations.t_ns[frames.index(shown.bounce.frame)]) - joint.t_ns) <= 10_000_000
    averaged = as_called(b_cam, None, fused)
    assert averaged.bounce.method == "average" and averaged.bounce.ci95_mm == fused.ci95_mm
    # paper 001's 2D method has no flight to fit jointly: the calls are averaged
    flat = [dataclasses.replace(c, measurement=dataclasses.replace(c.measurement, bounce=dataclasses.replace(c.measurement.bounce, method="begira2d")))
            for c in cams]
    assert joint_fit(flat, fused, BALL_R, 0.001) == (None, None)
    # one camera: nothing to fit jointly, nothing to explain
    one = fuse({"a": bounce_json(views[0].fit)}, 50.0, 12.0, "in")
    assert joint_fit(cams[:1], one, BALL_R, 0.001) == (None, None)
    # a camera whose clock is a frame off: refused, and the event says why
    late = _views(shot, np.random.default_rng(26), cals, offset_ns=25_000_000)
    joint, why = joint_fit(_cameras(late), fuse({v.name: bounce_json(v.fit) for v in late}, 50.0, 12.0, "in"), BALL_R, 0.001)
    assert joint is None and why.startswith("cameras_disagree: ") and "ms off camera a" in why


def test_a_joint_fit_that_breaks_leaves_the_averaged_call(cals, monkeypatch):
    import appliance.analysis.joint as joint_mod
    from appliance.daemon.fusion import joint_fit

    shot = Shot(5200.0, 30.0, np.array([12000.0, 1500.0, -5500.0]), np.array([9600.0, 1200.0, 3300.0]))
    views = _views(shot, np.random.default_rng(27), cals)
    fused = fuse({v.name: bounce_json(v.fit) for v in views}, 50.0, 12.0, "in")

    def broken(*a, **k):
        raise np.linalg.LinAlgError("singular matrix")

    monkeypatch.setattr(joint_mod, "fit_joint", broken)
    assert joint_fit(_cameras(views), fused, BALL_R, 0.001, id=4) == (None, "joint_fit_failed: singular matrix")


ACROSS = (4500.0, 7500.0, 4500.0)  # a third camera beside the court, looking across the line


def test_three_cameras_fit_one_flight_with_two_clock_offsets():
    """A line watched by three cameras: one flight, an offset for each camera after the first."""
    eyes = (None, OTHER_END, ACROSS)
    cams = [true_camera() if e is None else true_camera(e) for e in eyes]
    shot = Shot(5200.0, -35.0, np.array([12000.0, 1500.0, -5500.0]), np.array([9600.0, 1200.0, 3300.0]))
    rng = np.random.default_rng(28)
    views = [_view(n, shot, rng, cal, eye, 0.0, off) for n, cal, eye, off in zip("abc", cams, eyes, (0, 600_000, -400_000))]
    fit = fit_joint(views, PARAMS)
    assert abs(fit.distance_to_line_mm - shot.y_mm) < 0.5
    assert abs(fit.t_ns - 5_000_000_000) < 100_000
    assert fit.n_in + fit.n_out == sum(len(v.obs) for v in views)
    # the third camera's clock a frame off is named, the two that agree are not
    late = [views[0], views[1], dataclasses.replace(views[2], obs=dataclasses.replace(
        views[2].obs, t_ns=views[2].obs.t_ns + 25_000_000))]
    with pytest.raises(JointError) as exc:
        fit_joint(late, PARAMS)
    assert "camera c's" in str(exc.value)


def test_three_noisy_cameras_call_closer_than_two(cals):
    """Each further camera adds its view of the contact: over shots all three measure, the joint
    fit of three is at least as close as that of two (same centres for a and b)."""
    third = calibrated(np.random.default_rng(29), ACROSS)
    rng = np.random.default_rng(30)
    e2, e3, inside = [], [], []
    while len(e3) < 16:
        shot = random_shot(rng)
        try:
            views = _views(shot, rng, cals) + [_view("c", shot, rng, third, ACROSS, 0.3, 300_000)]
        except BounceError:
            continue
        e2.append(fit_joint(views[:2], PARAMS).distance_to_line_mm - shot.y_mm)
        f3 = fit_joint(views, PARAMS)
        e3.append(f3.distance_to_line_mm - shot.y_mm)
        inside.append(f3.ci95_mm[0] <= shot.y_mm <= f3.ci95_mm[1])
    assert np.sqrt(np.mean(np.square(e3))) <= np.sqrt(np.mean(np.square(e2)))
    assert np.mean(inside) >= 0.8


def test_the_joint_fit_leaves_out_what_each_camera_sees_after_the_ball_lands_again():
    """A low bounce lands a second time inside the window; each camera's own fit stops there, and
    so must the one flight fitted to both (its window is cut again from each camera's track)."""
    cams = true_camera(), true_camera(OTHER_END)
    rng = np.random.default_rng(25)
    shot = Shot(5200.0, 60.0, np.array([12000.0, 1500.0, -2400.0]), np.array([11000.0, 1400.0, 1300.0]))
    from appliance.analysis.measure import CourtGeometry, measure_track
    from appliance.analysis.tracker import TrackPoint

    court = CourtGeometry(line_width_mm=50.0, ball_diameter_mm=2 * BALL_R, contact_radius_mm=12.0, line_touch="in")
    views = []
    for cam, eye in zip(cams, (None, OTHER_END)):
        obs = observe(shot, rng, noise_px=0.0, n_side=10, n_after=20, eye=eye, land_again=True)
        pts = [TrackPoint(int(f), int(t), float(u), float(v), float(r), 0.9)
               for f, t, (u, v), r in zip(obs.frame, obs.t_ns, obs.uv, obs.radius_px)]
        own = min(measure_track(pts, cam, court, "ballistic", PARAMS).bounces, key=lambda b: abs(b.t_ns - 5_000_000_000))
        views.append(View("ab"[len(views)], obs, cam, own))
        assert abs(own.distance_to_line_mm - 60.0) < 0.5
    fit = fit_joint(views, PARAMS)
    assert abs(fit.distance_to_line_mm - 60.0) < 0.5
    assert fit.n_out <= 2 * 13  # 0.265 s of outgoing arc a camera


def test_the_joint_fit_leaves_out_what_a_camera_s_own_fit_left_out_past_a_landing():
    """A camera's own fit kept between the landings its track shows (bounds_ns) hands them to the
    joint fit: where its arcs would meet the court later (an outgoing arc bent upwards), the joint
    fit must not take the centres past the landing the own fit left out."""
    from appliance.analysis.bounce import arc_span_s
    from appliance.analysis.joint import _part

    shot = Shot(5000.0, 85.0, np.array([-19600.0, -6400.0, -2300.0]), np.array([-18600.0, -6000.0, 1300.0]))
    eye = (12000.0, 2500.0, 3000.0)
    cam = true_camera(eye)
    obs = observe(shot, np.random.default_rng(21), noise_px=0.0, n_side=9, n_after=20, eye=eye, land_again=True)
    landing_ns = 5_000_000_000 + int(2 * 1300.0 / 9806.65 * 1e9)
    own = fit_bounce(obs, cam, PARAMS, split_index=8, bounds_ns=(0, landing_ns))
    late = dataclasses.replace(own, v_out_mm_s=own.v_out_mm_s * np.array([1.0, 1.0, 1.2]))  # lands 53 ms late
    assert arc_span_s(late.v_in_mm_s, late.v_out_mm_s)[1] * 1e9 > landing_ns - own.t_ns + 2 * 20e6
    t0 = int(obs.t_ns[0])
    kept = lambda fit: t0 + np.round(_part(View("a", obs, cam, fit), t0, PARAMS).t_s * 1e9).astype(np.int64)
    assert kept(late).max() < landing_ns  # the own fit's bound
    assert kept(dataclasses.replace(late, bounds_ns=None)).max() > landing_ns + 20_000_000  # the arcs' alone


def _bent(obs, bias_px):
    """The centres of the 0.1 s after the contact moved `bias_px` down the image: a camera whose
    detector is pulled along the bounce (a streak, a shadow), so its own fit is off."""
    t_s = (obs.t_ns - 5_000_000_000) * 1e-9
    uv = obs.uv.copy()
    uv[(t_s > 0) & (t_s < 0.1), 1] += bias_px
    return dataclasses.replace(obs, uv=uv)


def _contradicting(cals, seed, bias_px):
    """Camera a (noisier, right) and camera b (sharper, its track bent) of one shot 30 mm out."""
    from appliance.analysis.measure import Measurement
    from appliance.daemon.fusion import CameraBounce

    shot = Shot(5200.0, 30.0, np.array([12000.0, 1500.0, -5500.0]), np.array([9600.0, 1200.0, 3300.0]))
    rng = np.random.default_rng(seed)
    oa = observe(shot, rng, noise_px=0.5)
    ob = _bent(observe(shot, rng, noise_px=0.2, eye=OTHER_END), bias_px)
    fa, fb = fit_bounce(oa, cals[0], PARAMS), fit_bounce(ob, cals[1], PARAMS)
    return shot, [CameraBounce("a", Measurement("OUT", fa, observations=oa), cals[0]),
                  CameraBounce("b", Measurement("OUT", fb, observations=ob), cals[1])]


def test_contradicting_cameras_report_the_one_whose_track_fits_one_flight(cals):
    from appliance.daemon.fusion import call_cameras

    # b's interval is the narrower one, but b is the camera that is wrong (12 mm long)
    shot, cams = _contradicting(cals, 0, 3.0)
    a, b = (c.measurement.bounce for c in cams)
    assert b.sigma_mm < a.sigma_mm and abs(b.distance_to_line_mm - shot.y_mm) > 10.0
    fused = fuse({c.name: bounce_json(c.measurement.bounce) for c in cams}, 50.0, 12.0, "in")
    assert fused.reason.startswith("cameras disagree") and fused.distance_to_line_mm == fused.per_camera["b"]
    call, joint, why = call_cameras(cams, 50.0, 12.0, "in", BALL_R, 0.001, id=7)
    assert joint is None and why == "cameras_contradict"
    assert call.distance_to_line_mm == fused.per_camera["a"]  # a's track bends less in the shared flight
    assert abs(call.distance_to_line_mm - shot.y_mm) < 5.0
    assert call.ci95_mm == fused.ci95_mm and call.verdict == fused.verdict == "OUT"  # still the hull's
    assert "a's track fits one flight best" in call.reason and call.per_camera == fused.per_camera
    # without a joint fit (analysis.joint_fit = false) the narrower interval's camera is reported
    assert call_cameras(cams, 50.0, 12.0, "in", BALL_R, None)[0] == fused
    # bent further, on every draw, the shared flight picks the right camera
    for seed in range(5):
        shot, cams = _contradicting(cals, seed, 4.0)
        call, _, _ = call_cameras(cams, 50.0, 12.0, "in", BALL_R, 0.001)
        assert call.reason is not None and call.distance_to_line_mm == call.per_camera["a"]


def test_a_tie_break_that_breaks_leaves_the_narrower_interval(cals, monkeypatch):
    import appliance.analysis.joint as joint_mod
    from appliance.daemon.fusion import call_cameras

    _, cams = _contradicting(cals, 0, 3.0)
    fused = fuse({c.name: bounce_json(c.measurement.bounce) for c in cams}, 50.0, 12.0, "in")

    def broken(*a, **k):
        raise np.linalg.LinAlgError("singular matrix")

    monkeypatch.setattr(joint_mod, "rms_growth", broken)
    assert call_cameras(cams, 50.0, 12.0, "in", BALL_R, 0.001) == (fused, None, "cameras_contradict")
