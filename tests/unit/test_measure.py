import dataclasses

import numpy as np
import pytest

from appliance.analysis.bounce import BallisticParams
from appliance.analysis.calibration import CalibrationError
from appliance.analysis.detector import Detection
from appliance.analysis.measure import ClipError, CourtGeometry, decode_clip, measure_detections, measure_frames, measure_track
from appliance.analysis.tracker import TrackPoint
from synth_bounce import BALL_R, Shot, calibrated, observe

COURT = CourtGeometry(line_width_mm=50.0, ball_diameter_mm=2 * BALL_R, contact_radius_mm=12.0, line_touch="in")


@pytest.fixture(scope="module")
def cal():
    return calibrated(np.random.default_rng(21))


def _points(obs):
    return [TrackPoint(int(f), int(t), float(u), float(v), float(r), 0.9) for f, t, (u, v), r in zip(obs.frame, obs.t_ns, obs.uv, obs.radius_px)]


def _shot(y):
    return Shot(4500.0, y, np.array([10000.0, 1000.0, -5000.0]), np.array([8000.0, 800.0, 2800.0]))


def test_clear_out_and_clear_in(cal):
    rng = np.random.default_rng(22)
    m = measure_track(_points(observe(_shot(60.0), rng)), cal, COURT)
    assert m.verdict == "OUT" and abs(m.bounce.distance_to_line_mm - 60.0) < 8.0
    doc = m.to_json()
    assert set(doc) == {"verdict", "bounce", "bounces", "reason", "timings_ms"}
    assert set(doc["bounce"]) == {"t_ns", "frame", "x_mm", "y_mm", "distance_to_line_mm", "ci95_mm", "method"}
    assert doc["reason"] is None and "fit" in doc["timings_ms"]
    m = measure_track(_points(observe(_shot(-80.0), rng)), cal, COURT)
    assert m.verdict == "IN"
    m = measure_track(_points(observe(_shot(-80.0), rng)), cal, COURT, method="begira2d")
    assert m.bounce.method == "begira2d" and m.verdict in ("IN", "TOO_CLOSE_TO_CALL")


def test_close_call_is_too_close(cal):
    rng = np.random.default_rng(23)
    m = measure_track(_points(observe(_shot(12.0), rng, noise_px=0.5)), cal, COURT)  # on the boundary
    assert m.verdict == "TOO_CLOSE_TO_CALL"
    assert m.bounce.ci95_mm[0] < 12.0 < m.bounce.ci95_mm[1]


def test_no_bounce_reasons(cal):
    rng = np.random.default_rng(24)
    assert measure_detections([[] for _ in range(30)], list(range(0, 600_000_000, 20_000_000)), cal, COURT).reason == "no_ball"
    # The frames around the contact are missing: the ball was not seen at the bounce.
    obs = observe(_shot(30.0), rng, drop=(8, 9, 10, 11, 12, 13, 14))
    m = measure_track(_points(obs), cal, COURT)
    assert m.verdict == "NO_BOUNCE" and m.reason == "ball_not_seen_at_bounce"
    # Calibrated on marks far from the bounce only.
    small = calibrated(np.random.default_rng(25))
    small.marks_court_mm = small.marks_court_mm[small.marks_court_mm[:, 0] <= 1500.0]
    m = measure_track(_points(observe(_shot(30.0), rng)), small, COURT)
    assert m.verdict == "NO_BOUNCE" and m.reason == "outside_calibrated_area"


def test_two_balls_in_view(cal):
    rng = np.random.default_rng(26)
    a = observe(_shot(30.0), rng)
    b = observe(Shot(6500.0, -900.0, np.array([-9000.0, 500.0, -4000.0]), np.array([-7000.0, 400.0, 2500.0])), rng)
    dets = [[Detection(i, *a.uv[i], 5.0, 0.95), Detection(i, *b.uv[i], 5.0, 0.93)] for i in range(len(a))]
    m = measure_detections(dets, a.t_ns.tolist(), cal, COURT)
    assert m.verdict == "NO_BOUNCE" and m.reason == "two_balls"


def test_frames_of_another_size_are_refused(cal):
    with pytest.raises(CalibrationError) as exc:
        measure_frames([np.zeros((480, 640), np.uint8)] * 3, [0, 1, 2], cal, COURT, detector=object())
    assert exc.value.hint


def test_decode_clip_errors_and_times(tmp_path):
    bad = tmp_path / "bad.ts"
    bad.write_bytes(b"\x47garbage" * 1000)
    with pytest.raises(ClipError):
        decode_clip(bad)
    with pytest.raises(ClipError):
        decode_clip(tmp_path / "missing.ts")
    import av

    path = tmp_path / "ok.ts"
    with av.open(str(path), "w", format="mpegts") as out:
        st = out.add_stream("libx264", rate=50)
        st.width, st.height, st.pix_fmt = 64, 48, "yuv420p"
        for i in range(6):
            f = av.VideoFrame.from_ndarray(np.full((48, 64), 40 * i, np.uint8), format="gray").reformat(format="yuv420p")
            f.pts = i * 1800  # 50 fps on the 90 kHz clock
            from fractions import Fraction
            f.time_base = Fraction(1, 90000)
            for p in st.encode(f):
                out.mux(p)
        for p in st.encode():
            out.mux(p)
    frames, t_ns = decode_clip(path)
    assert len(frames) == 6 and frames[0].shape == (48, 64)
    assert np.allclose(np.diff(t_ns), 20_000_000, atol=20_000)


def test_a_second_track_that_does_not_bounce_is_no_second_ball(cal):
    # e.g. the ball's shadow or a shoe strung into a track: it moves, but no bounce explains it
    rng = np.random.default_rng(27)
    a = observe(_shot(30.0), rng)
    junk = [(200.0 + 9.0 * i, 600.0 - 2.0 * i + 0.5 * np.sin(i)) for i in range(len(a))]
    dets = [[Detection(i, *a.uv[i], 5.0, 0.95), Detection(i, *junk[i], 5.0, 0.93)] for i in range(len(a))]
    m = measure_detections(dets, a.t_ns.tolist(), cal, COURT)
    assert m.verdict == "OUT" and abs(m.bounce.distance_to_line_mm - 30.0) < 8.0


def test_the_call_is_on_the_bounce_not_on_the_ball_leaving_the_view(cal):
    # half a second of flight either side of the contact, as in the trigger window
    rng = np.random.default_rng(28)
    m = measure_track(_points(observe(_shot(-40.0), rng, n_side=25)), cal, COURT)
    assert m.verdict == "IN"
    assert abs(m.bounce.t_ns - 5_000_000_000) < 3_000_000  # contact at t0_ns
    assert abs(m.bounce.distance_to_line_mm + 40.0) < 8.0


def test_two_splits_of_one_bounce_are_one_bounce():
    import dataclasses

    from appliance.analysis.bounce import BounceFit
    from appliance.analysis.measure import one_per_bounce

    base = BounceFit(t_ns=1_000_000_000, frame=10, x_mm=0.0, y_mm=0.0, distance_to_line_mm=-15.0, sigma_mm=8.0,
                     sigma_fit_mm=8.0, sigma_calib_mm=0.0, ci95_mm=(-31.0, 1.0), v_in_mm_s=np.zeros(3),
                     v_out_mm_s=np.zeros(3), rms_px=0.8, n_in=18, n_out=6, outliers=[])
    twin = dataclasses.replace(base, t_ns=base.t_ns - 15_000_000, distance_to_line_mm=-345.0, sigma_mm=21.0)
    later = dataclasses.replace(base, t_ns=base.t_ns + 400_000_000, sigma_mm=30.0)
    kept = one_per_bounce([later, twin, base], 1.5 * 20e6)
    assert [f.distance_to_line_mm for f in kept] == [-15.0, -15.0]
    assert [f.t_ns for f in kept] == [base.t_ns, later.t_ns]


def test_a_centre_the_sphere_fit_could_not_refine_counts_less(cal):
    """refine_track marks each point refined (True) or not (False); the bounce fit weighs a
    centre by the inverse of its expected error, so a detector centre that stayed (2 px off next
    to the contact: the ball over the painted line) pulls the call less than a refined one."""
    from appliance.analysis.measure import centre_weights

    rng = np.random.default_rng(23)
    obs = observe(_shot(30.0), rng, noise_px=0.2)
    truth = measure_track(_points(obs), cal, COURT).bounce.distance_to_line_mm
    n_in = int(np.sum(obs.t_ns < 5_000_000_000))  # the contact is at 5 s
    obs.uv[n_in] += [0.0, 2.0]  # the first centre after the contact, pulled down by 2 px
    plain = _points(obs)
    marked = [dataclasses.replace(p, refined=(i != n_in)) for i, p in enumerate(plain)]
    assert centre_weights(plain) is None  # never refined: all alike, as before
    w = centre_weights(marked)
    assert w[n_in] < 0.5 * np.median(w)
    # the weights alone: the check for a stray centre at the contact (BallisticParams.contact_outlier_t,
    # test_bounce.py) would drop this one whatever its weight
    prm = BallisticParams(ball_radius_mm=BALL_R, contact_outlier_t=0.0)
    pulled = abs(measure_track(plain, cal, COURT, params=prm).bounce.distance_to_line_mm - truth)
    weighted = abs(measure_track(marked, cal, COURT, params=prm).bounce.distance_to_line_mm - truth)
    assert pulled > 1.0  # the stray centre moves the plain call ...
    assert weighted < 0.5 * pulled  # ... and much less once it counts less


def test_larger_balls_count_less_than_small_ones():
    from appliance.analysis.measure import centre_sigma_px

    assert centre_sigma_px(3.0, True) < centre_sigma_px(6.0, True) < centre_sigma_px(9.0, True)
    assert centre_sigma_px(3.0, True) < centre_sigma_px(3.0, None) < centre_sigma_px(3.0, False)


def test_the_call_does_not_depend_on_where_the_frame_clock_started(cal):
    """The daemon measures on the sensor clock (~1e13 ns after boot), `courtside measure` on a
    clip's own times (from 0) moved there afterwards: the same frames must give the same call to
    the last digit. Absolute times turned into seconds before their differences carry float
    rounding (1e-12 s) that the sphere fits' accept/reject decisions amplify: a redo of a daemon's
    window once came out 1.6 mm away from the call."""
    import cv2

    from synth_bounce import H, W, centres, silhouette_px, true_camera

    shot = _shot(30.0)
    cam = true_camera()
    t_s = (np.arange(-14, 14) + 0.37) / 50.0
    rng = np.random.default_rng(5)
    frames, dets = [], []
    for k, t in enumerate(t_s):  # a blurred ball: its image swept over the 2 ms exposure
        acc = np.zeros((H, W), np.float32)
        for s in np.linspace(-0.001, 0.001, 9):
            (u, v), = silhouette_px(cam, centres(shot, np.array([t + s])))
            r = cam.K[0, 0] * BALL_R / np.linalg.norm(centres(shot, np.array([t + s]))[0] @ cam.R.T + cam.tvec)
            img = np.zeros((H, W), np.uint8)
            cv2.circle(img, (int(round(u * 16)), int(round(v * 16))), int(round(r * 16)), 170, -1, cv2.LINE_AA, shift=4)
            acc += img.astype(np.float32) / 9.0
        frames.append(np.clip(60.0 + acc + rng.normal(0.0, 2.0, (H, W)), 0, 255).astype(np.uint8))
        (u, v), = silhouette_px(cam, centres(shot, np.array([t])))
        dets.append([Detection(k, float(u) + rng.normal(0, 0.3), float(v) + rng.normal(0, 0.3), float(r), 0.9)])

    class Given:
        def detect(self, f):
            return dets

    t_ns = [5_000_000_000 + int(round(t * 1e9)) for t in t_s]
    calls = []
    for origin_ns in (0, 16_198_174_073_927 - 5_000_000_000, -4_000_000_000):
        m = measure_frames(frames, [t + origin_ns for t in t_ns], cal, COURT, "ballistic", detector=Given(), exposure_us=2000.0)
        assert m.bounce is not None and m.timings_ms.get("refine", 0) > 0  # refined: the fits ran
        calls.append((m.bounce.distance_to_line_mm, m.bounce.t_ns - origin_ns, tuple(m.bounce.ci95_mm)))
    assert calls[1] == calls[0] and calls[2] == calls[0]


def test_the_ball_s_track_gets_the_centre_network_s_second_look_in_the_frames(cal):
    """The centre network looks at the chosen ball's points only, in the frames the detections came
    from, and the fit is made from its centres; without frames or a network the detections stand."""
    rng = np.random.default_rng(29)
    a = observe(_shot(30.0), rng, noise_px=0.0)
    frames = [np.zeros((8, 8), np.uint8)] * len(a)
    true_uv = {int(f): tuple(uv) for f, uv in zip(a.frame, a.uv)}
    dets = [[Detection(int(f), u + 1.0, v - 0.8, 5.0, 0.95)] for f, (u, v) in zip(a.frame, a.uv)]

    class Truthful:  # a network that finds the exact centre the detector missed
        def __init__(self) -> None:
            self.frames: list[int] = []

        def centres(self, gray, hits):
            assert gray is frames
            self.frames += [i for i, _, _ in hits]
            return np.array([true_uv[i] for i, _, _ in hits])

    net = Truthful()
    looked = measure_detections(dets, a.t_ns.tolist(), cal, COURT, frames=frames, centre_net=net)
    assert sorted(net.frames) == sorted(true_uv) and "centre" in looked.timings_ms
    assert np.allclose(looked.observations.uv, [true_uv[int(f)] for f in looked.observations.frame])
    plain = measure_detections(dets, a.t_ns.tolist(), cal, COURT, centre_net=None, frames=frames)
    assert np.allclose(plain.observations.uv - looked.observations.uv, [1.0, -0.8])
    assert abs(looked.bounce.distance_to_line_mm - 30.0) < abs(plain.bounce.distance_to_line_mm - 30.0) + 1e-6
