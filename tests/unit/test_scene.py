"""The court world's image physics and truth: anti-aliasing, blur, gain, noise, determinism, marks."""

import numpy as np
import pytest

from hw_mocks.camera_model import PinholeCamera
from hw_mocks.physics import G_MM_S2, BallParams, Flight
from hw_mocks.presets import make_world
from hw_mocks.scene import CourtWorld, PlayerSpec, SceneConfig

W, H = 320, 240


def _hanging(p, t0=1.0, v=(0.0, 0.0, 0.0), lead_s=0.02):
    """A flight that passes p at t0 with velocity v (started lead_s earlier)."""
    g = np.array([0.0, 0.0, -G_MM_S2])
    v0 = np.asarray(v, float) - g * lead_s
    p0 = np.asarray(p, float) - v0 * lead_s - 0.5 * g * lead_s**2
    return Flight.from_launch(p0, v0, t0 - lead_s, BallParams(), t0 + 0.05)


def _flat_world(flights, cam=None, **kw) -> CourtWorld:
    cam = cam or PinholeCamera.look_at((0, 0, 1500), (0, 3000, 1500), 300.0, W, H)
    base = dict(camera=cam, flights=flights, shading=False, shadows=False, blur=False, noise=0.0,
                court_texture=0.0, light_variation=0.0, lines=(), exposure_us=2000.0, gain_db=0.0)
    base.update(kw)
    return CourtWorld(SceneConfig(**base))


def _coverage(world, p, t=1.0):
    """Exact coverage map α of a ball at p from the world's own ball layer."""
    rect = world._ball_rect(np.array([p]), 2.0)
    times = np.full((1, rect[1] - rect[0]), t)
    alpha, _ = world.ball_layer(lambda tt: np.broadcast_to(np.asarray(p, float), tt.shape + (3,)), times, rect)
    return rect, alpha


def _centroid(rect, a):
    y0, _, x0, _ = rect
    yy, xx = np.mgrid[0:a.shape[0], 0:a.shape[1]]
    return np.array([(xx * a).sum() / a.sum() + x0, (yy * a).sum() / a.sum() + y0])


@pytest.mark.parametrize("p", [(0.0, 3000.0, 1500.0), (13.7, 2500.0, 1491.2), (1000.0, 2300.0, 800.0), (-650.0, 1500.0, 1980.0)])
def test_coverage_centroid_is_the_silhouette_centre(p):
    world = _flat_world([])
    cam = world.camera
    rect, a = _coverage(world, p)
    c = _centroid(rect, a)
    sil = cam.silhouette_center_px(np.array([p]), world.config.ball.radius_mm)[0]
    assert np.linalg.norm(c - sil) < 0.05
    if abs(p[0]) < 100:  # near the axis the outline is a circle: coverage integrates to its area
        rad = cam.sphere_radius_px(np.array([p]), world.config.ball.radius_mm)[0]
        assert a.sum() == pytest.approx(np.pi * rad**2, rel=0.03)


def test_off_axis_silhouette_differs_from_centre_projection():
    cam = PinholeCamera.look_at((0, 0, 1500), (0, 3000, 1500), 150.0, W, H)  # wide angle
    world = _flat_world([], cam=cam)
    p = (-300.0, 400.0, 1750.0)  # near the image corner, close to the lens: a big, stretched outline
    rect, a = _coverage(world, p)
    c = _centroid(rect, a)
    ctr = cam.project(np.array([p]))[0]
    sil = cam.silhouette_center_px(np.array([p]), 31.5)[0]
    assert np.linalg.norm(sil - ctr) > 0.2  # a real, measurable difference
    assert np.linalg.norm(c - ctr) > 0.15 and np.linalg.norm(c - sil) < 0.05
    # the truth stays the projection of the 3D centre
    world2 = _flat_world([_hanging(p)], cam=cam)
    tr = world2.frame_truth(1_000_000_000)
    np.testing.assert_allclose(tr.center_px, ctr, atol=1e-9)


def test_rendered_frame_centroid_matches_coverage():
    p = (300.0, 2600.0, 1400.0)
    world = _flat_world([_hanging(p)])
    bg = world.background().astype(float)
    img = world.render(1_000_000_000).astype(float)
    diff = img - bg
    sil = world.camera.silhouette_center_px(np.array([p]), 31.5)[0]
    ys, xs = np.nonzero(np.abs(diff) > 0)
    wgt = diff[ys, xs]
    c = np.array([(xs * wgt).sum() / wgt.sum(), (ys * wgt).sum() / wgt.sum()])
    assert np.linalg.norm(c - sil) < 0.1  # 8-bit rounding of the edge pixels costs a little


def _blur_length_px(world, t_ns, exposure_us):
    bg = world.background(exposure_us).astype(float)
    img = world.render(t_ns, exposure_us).astype(float)
    d = np.clip(img - bg, 0, None)
    xs = np.arange(d.shape[1])
    wx = d.sum(axis=0)
    mx = (xs * wx).sum() / wx.sum()
    return np.sqrt(max((((xs - mx) ** 2) * wx).sum() / wx.sum(), 0.0))


def test_blur_length_grows_linearly_with_exposure():
    v = (30_000.0, 0.0, 0.0)  # 30 m/s sideways, 3 m in front of the camera
    world = _flat_world([_hanging((0.0, 3000.0, 1500.0), v=v)], blur=True, lighting=55.0)
    still = _flat_world([_hanging((0.0, 3000.0, 1500.0), v=v)], blur=False, lighting=55.0)
    sig0 = _blur_length_px(still, 1_000_000_000, 1000.0)
    lengths = []
    for exp in (1000.0, 2000.0, 4000.0):
        sig = _blur_length_px(world, 1_000_000_000, exp)
        lengths.append(np.sqrt(12 * (sig**2 - sig0**2)))  # box blur of length L adds L²/12
    expected = [30_000.0 * e * 1e-6 * 300.0 / 3000.0 for e in (1000.0, 2000.0, 4000.0)]  # 3, 6, 12 px
    np.testing.assert_allclose(lengths, expected, rtol=0.08)
    assert lengths[2] / lengths[0] == pytest.approx(4.0, rel=0.05)


def test_mean_brightness_scales_with_gain_and_exposure():
    world = _flat_world([], noise=1.0, court_texture=0.1, lighting=20.0)
    rng = np.random.default_rng(0)
    m0 = world.render(0, 2000.0, 0.0, rng).mean()
    m6 = world.render(0, 2000.0, 6.0, rng).mean()
    m12 = world.render(0, 2000.0, 12.0, rng).mean()
    e2 = world.render(0, 4000.0, 0.0, rng).mean()
    assert m6 / m0 == pytest.approx(10 ** (6 / 20), rel=0.01)
    assert m12 / m0 == pytest.approx(10 ** (12 / 20), rel=0.01)
    assert e2 / m0 == pytest.approx(2.0, rel=0.01)
    # clipped at 255
    assert world.render(0, 40000.0, 24.0, rng).max() == 255


def test_noise_grows_with_gain():
    world = _flat_world([], noise=1.0, lighting=5.0)  # dark enough that 18 dB does not clip
    rng = np.random.default_rng(3)
    stds = []
    for g in (0.0, 6.0, 12.0, 18.0):
        clean = world.background(2000.0, g).astype(float)
        stds.append(float((world.render(0, 2000.0, g, rng).astype(float) - clean).std()))
    assert all(b > a for a, b in zip(stds, stds[1:]))
    assert stds[3] / stds[1] == pytest.approx(10 ** (12 / 20), rel=0.1)
    # the frame-to-frame noise is not the same field twice
    a, b = world.render(0, 2000.0, 12.0, rng), world.render(0, 2000.0, 12.0, rng)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 0.5


def test_determinism_by_seed():
    def frame(seed):
        w = make_world("begira", seed, width=W, height=H)
        t = w.bounces()[0].t_ns - 20_000_000
        return w, w.render(t, rng=np.random.default_rng(7))

    (w1, f1), (w2, f2), (w3, f3) = frame(4), frame(4), frame(5)
    np.testing.assert_array_equal(f1, f2)
    assert w1.bounces() == w2.bounces()
    assert w1.bounces()[0] != w3.bounces()[0]
    assert not np.array_equal(f1, f3)


def test_begira_bounce_truth_and_shot():
    for seed in range(4):
        w = make_world("begira", seed, width=W, height=H)
        b = w.bounces()[0]
        assert 500 <= b.x_mm <= 9000 and abs(b.distance_to_line_mm) <= 200 and b.distance_to_line_mm == b.y_mm
        f = w.flights_between(0, 10)[0]
        p = f.position(b.t_ns / 1e9)
        np.testing.assert_allclose(p, [b.x_mm, b.y_mm, w.config.ball.radius_mm], atol=1e-6)
        speed = np.linalg.norm(f.bounces[0].v_in)
        assert 20_000 <= speed <= 30_000
        tr = w.frame_truth(b.t_ns)
        assert tr.visible and tr.radius_px > 0.5  # a quarter of 720p


def test_ball_is_shaded_and_casts_a_shadow():
    w = make_world("begira", 2, width=640, height=360, noise=0.0, players=0)
    b = w.bounces()[0]
    t = b.t_ns - 6_000_000  # just before the bounce, close to its shadow
    tr = w.frame_truth(t)
    img = w.render(t).astype(float)
    bg = w.background().astype(float)
    u, v = (int(round(c)) for c in tr.center_px)
    r = int(np.ceil(tr.radius_px)) + 1
    ball = img[v - r:v + r + 1, u - r:u + r + 1]
    assert ball.max() - ball[ball > bg.mean()].min() > 10  # not a flat disc
    darker = (img < bg - 4).sum()
    assert darker > 3  # a shadow on the court


def test_marks_are_true_projections():
    w = make_world("begira", 1, width=W, height=H, board=True)
    m = w.marks()
    assert m["image_size"] == [W, H] and len(m["marks"]) >= 20
    court = np.array([[*mk["court_mm"], 0.0] for mk in m["marks"]])
    np.testing.assert_allclose(np.array([mk["image_px"] for mk in m["marks"]]), w.camera.project(court), atol=1e-9)
    noisy = w.marks(0.5, np.random.default_rng(0))
    d = np.array([mk["image_px"] for mk in noisy["marks"]]) - w.camera.project(court)
    assert 0.3 < d.std() < 0.7
    kinds = {mk["kind"] for mk in m["marks"]}
    assert kinds == {"line_corner", "board_corner"}


def test_marks_never_include_points_the_lens_folds_back_into_the_image():
    # begira seed 2028: court corners behind the camera's side, far off axis, land inside the
    # 1280x720 image through the distortion polynomial; an installer could never click them
    w = make_world("begira", 2028, players=0, seen_s=0.08)
    marks = w.marks()["marks"]
    court = np.array([[*mk["court_mm"], 0.0] for mk in marks])
    assert len(marks) >= 8 and w.camera.in_field(court).all()
    from appliance.analysis.calibration import calibrate_from_marks, marks_from_json

    cal = calibrate_from_marks(marks_from_json(w.marks(0.5, np.random.default_rng(0), include_intrinsics=True)))
    assert cal.rms_px < 1.0


def test_value_noise_samples_maps_longer_than_opencv_remap_takes():
    from hw_mocks.scene import _value_noise

    rng_u = np.random.default_rng(0)
    u = (rng_u.random((1, 40_000)) * 300).astype(np.float32)
    v = (rng_u.random((1, 40_000)) * 300).astype(np.float32)
    long = _value_noise(np.random.default_rng(1), u, v)
    short = _value_noise(np.random.default_rng(1), u[:, :20_000], v[:, :20_000])
    assert long.shape == u.shape
    np.testing.assert_array_equal(long[:, :20_000], short)


@pytest.mark.parametrize("texture, variation, seed", [(0.3, 0.0, 30), (0.0, 0.6, 14)])
def test_strong_texture_or_light_variation_never_gives_a_negative_radiance(texture, variation, seed):
    # Both are Gaussian noise: their deepest dips would be a negative albedo or light, which the
    # sensor model turned into NaN grey levels (691 and 106 pixels of these views).
    cam = PinholeCamera.look_at((-3000, 0, 3000), (4000, 0, 0), 800.0, 640, 360)
    world = CourtWorld(SceneConfig(camera=cam, flights=[], court_texture=texture, light_variation=variation,
                                   gain_db=18.0, seed=seed))
    assert np.all(np.isfinite(world._rad0)) and world._rad0.min() > 0
    with np.errstate(all="raise"):
        frame = world.render(0)
    assert frame.dtype == np.uint8

def test_rally_is_endless_and_shared_by_both_viewpoints():
    a = make_world("rally", 3, width=W, height=H, period_s=3.0)
    b = make_world("rally", 3, width=W, height=H, period_s=3.0, camera="b")
    ba, bb = a.bounces(0, 30_000_000_000), b.bounces(0, 30_000_000_000)
    assert ba == bb
    first = [x for x in ba if x.t_ns // 3_000_000_000 == x.t_ns // 3_000_000_000]
    firsts = {}
    for x in first:
        firsts.setdefault(x.t_ns // 3_000_000_000, x)
    assert len(firsts) == 10 and all(abs(x.distance_to_line_mm) <= 200 for x in firsts.values())
    assert not np.allclose(a.camera.center_mm, b.camera.center_mm)
    with pytest.raises(Exception):
        a.bounces()


def test_player_occludes_ball():
    cam = PinholeCamera.look_at((0, 0, 1500), (0, 6000, 1000), 300.0, W, H)
    p = (0.0, 6000.0, 1000.0)
    player = PlayerSpec((0.0, 3000.0), (0.0, 3000.0001), speed_mm_s=1e-6)
    w = _flat_world([_hanging(p)], cam=cam, players=(player,))
    assert w.frame_truth(1_000_000_000).occluded
    w2 = _flat_world([_hanging(p)], cam=cam, players=())
    assert not w2.frame_truth(1_000_000_000).occluded and w2.frame_truth(1_000_000_000).visible


def test_rolling_shutter_shifts_the_ball():
    v = (20_000.0, 0.0, 0.0)
    p = (0.0, 3000.0, 1000.0)  # below the optical axis: rows after the middle one
    glob = _flat_world([_hanging(p, v=v)], lighting=20.0)
    roll = _flat_world([_hanging(p, v=v)], lighting=20.0, row_delay_us=30.0)
    def cx(w):
        d = np.clip(w.render(1_000_000_000).astype(float) - w.background().astype(float), 0, None)
        return (np.arange(W) * d.sum(0)).sum() / d.sum()
    v_row = glob.frame_truth(1_000_000_000).center_px[1]
    dt = (v_row - (H - 1) / 2) * 30e-6
    expect = 20_000.0 * dt * 300.0 / 3000.0
    assert cx(roll) - cx(glob) == pytest.approx(expect, rel=0.15, abs=0.05)


def test_render_clip_writes_ts_truth_and_marks(tmp_path):
    import json

    import av

    from hw_mocks.render import render_clip, ts_pts

    w = make_world("begira", 6, width=W, height=H, t_contact_s=0.3)
    clip = render_clip(w, tmp_path, 0.6, gop_s=0.2)
    truth = json.loads(clip.truth.read_text())
    assert truth["preset"] == "begira" and truth["seed"] == 6 and truth["fps"] == 50.0
    assert set(truth["camera"]) == {"K", "dist", "rvec", "tvec", "width", "height"}
    assert truth["ball"]["diameter_mm"] == 63.0 and truth["line"]["width_mm"] == 50.0
    frames = truth["frames"]
    assert len(frames) == 30 and [f["index"] for f in frames] == list(range(30))
    assert set(frames[0]) == {"index", "t_ns", "center_mm", "center_px", "radius_px", "visible", "occluded",
                              "exposure_us", "gain_db"}
    assert truth["bounces"][0]["t_ns"] == 300_000_000
    assert truth["bounces"][0]["distance_to_line_mm"] == truth["bounces"][0]["y_mm"]
    marks = json.loads(clip.marks.read_text())
    assert marks["image_size"] == [W, H] and marks["marks"]
    with av.open(str(clip.clip)) as c:
        decoded = [(f.pts, f.key_frame, f.to_ndarray(format="gray")) for f in c.decode(video=0)]
    assert [p for p, _, _ in decoded] == [ts_pts(f["t_ns"]) for f in frames]
    assert [i for i, (_, k, _) in enumerate(decoded) if k] == [0, 10, 20]
    # the decoded picture is the rendered one, up to compression (which eats part of the sensor noise)
    ref = w.render(frames[5]["t_ns"], rng=np.random.default_rng([6, 5, 0xF0])).astype(float)
    dec = decoded[5][2].astype(float)
    assert abs(dec.mean() - ref.mean()) < 1.0 and np.corrcoef(dec.ravel(), ref.ravel())[0, 1] > 0.9


def test_sim_render_cli(tmp_path, capsys):
    from appliance.cli import main

    rc = main(["sim", "render", "--preset", "begira", "--seed", "2", "--out", str(tmp_path), "--duration", "0.2s"])
    out = capsys.readouterr().out
    assert rc == 0
    assert (tmp_path / "clip.ts").stat().st_size > 0 and (tmp_path / "truth.json").exists()
    assert "distance to line" in out and "bounce 1: t=0.100000 s" in out
    assert main(["sim", "render", "--preset", "nope", "--out", str(tmp_path)]) == 2


def test_every_pixel_sees_the_court_where_the_camera_model_says() -> None:
    # The court, its lines and the ball's shadow are drawn from the per-pixel rays: cv2.remap's
    # fixed-point weights put them up to 0.39 px off, periodic with the 8 px grid they are
    # interpolated from.
    from hw_mocks.scene import _frame_rays

    cam = make_world("begira", 3001).camera
    rays = _frame_rays(cam)
    rng = np.random.default_rng(0)
    px = np.column_stack([rng.integers(0, cam.width, 400), rng.integers(0, cam.height, 400)])
    exact = cam.rays_world(px.astype(float))
    got = rays[px[:, 1], px[:, 0]]
    # as pixels: the camera-axes rays' normalised coordinates times the focal length
    to_cam = lambda d: d @ cam.R.T  # noqa: E731
    e, g = to_cam(exact), to_cam(got)
    err_px = np.hypot(*(e[:, :2] / e[:, 2:] - g[:, :2] / g[:, 2:]).T) * cam.focal_px
    assert err_px.max() < 1e-3
