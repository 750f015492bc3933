"""PinholeCamera: projection identical to OpenCV, pose helpers, serialisation."""

import cv2
import numpy as np
import pytest

from hw_mocks.camera_model import PinholeCamera


def _camera(dist=(-0.12, 0.05, 1e-3, -2e-3, -0.01)) -> PinholeCamera:
    return PinholeCamera.look_at((-500, 2500, 3000), (4500, 0, 0), 980.0, 1280, 720, dist=dist, roll_deg=12.0)


def test_projection_equals_cv2_projectpoints():
    cam = _camera()
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(0, 9000, 200), rng.uniform(-2000, 2000, 200), rng.uniform(0, 1500, 200)])
    ref = cv2.projectPoints(pts.reshape(-1, 1, 3), cam.rvec, cam.tvec, cam.K, cam.dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(cam.project(pts), ref, atol=1e-7)
    np.testing.assert_allclose(cam.project_cv2(pts), ref, atol=0)


def test_look_at_pose():
    cam = PinholeCamera.look_at((100, 2000, 3000), (4000, -100, 0), 900.0, 1280, 720)
    np.testing.assert_allclose(cam.center_mm, [100, 2000, 3000], atol=1e-9)
    np.testing.assert_allclose(cam.project(np.array([[4000, -100, 0]]))[0], [639.5, 359.5], atol=1e-9)
    np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    # z up in the world is "up" in the image (smaller v) for an unrolled camera
    uv = cam.project(np.array([[4000, -100, 0], [4000, -100, 500]]))
    assert uv[1, 1] < uv[0, 1]


def test_undistort_inverts_projection_and_ground_point():
    cam = _camera()
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(500, 9000, 50), rng.uniform(-1000, 1000, 50), np.zeros(50)])
    uv = cam.project(pts)
    pc = cam.to_camera(pts)
    np.testing.assert_allclose(cam.undistort_px(uv), pc[:, :2] / pc[:, 2:], atol=1e-9)
    np.testing.assert_allclose(cam.ground_point(uv), pts[:, :2], atol=1e-5)


def test_dict_round_trip():
    cam = _camera()
    back = PinholeCamera.from_dict(cam.to_dict())
    for a in ("K", "dist", "rvec", "tvec"):
        np.testing.assert_array_equal(getattr(back, a), getattr(cam, a))
    assert (back.width, back.height) == (1280, 720)


def test_silhouette_centre_off_axis():
    cam = PinholeCamera.look_at((0, 0, 0), (0, 1000, 0), 500.0, 640, 480)
    on_axis = np.array([[0.0, 1000.0, 0.0]])
    np.testing.assert_allclose(cam.silhouette_center_px(on_axis, 50.0), cam.project(on_axis), atol=1e-9)
    off = np.array([[600.0, 1000.0, 300.0]])
    sil, ctr = cam.silhouette_center_px(off, 50.0)[0], cam.project(off)[0]
    pp = cam.K[:2, 2]
    # the outline's centre lies farther out along the same radial line
    assert np.linalg.norm(sil - pp) > np.linalg.norm(ctr - pp) + 0.5
    v1, v2 = sil - pp, ctr - pp
    assert abs(v1[0] * v2[1] - v1[1] * v2[0]) / np.linalg.norm(v1) / np.linalg.norm(v2) < 1e-9


def test_rejects_long_distortion():
    with pytest.raises(Exception):
        PinholeCamera(np.eye(3), np.zeros(8), np.zeros(3), np.zeros(3), 10, 10)


def test_points_far_off_axis_do_not_fold_back_into_the_image() -> None:
    # Strong barrel distortion: r(1 - 0.3 r²) turns back at r ≈ 1.05, just outside the view.
    cam = PinholeCamera.look_at([0, -5000, 1500], [0, 0, 0], 700.0, 1280, 720, dist=[-0.3, 0, 0, 0, 0])
    ahead = np.array([[0.0, 0.0, 0.0]])
    assert cam.in_field(ahead)[0]
    # March a point sideways: once the lens model stops being monotonic it must leave the field.
    xs = np.linspace(0, 60000, 400)
    pts = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=1)
    ok = cam.in_field(pts)
    assert ok[0] and not ok[-1]
    u = cam.project(pts)[:, 0]
    assert np.any(np.diff(u) < 0)  # the raw polynomial does fold back: the check matters
    # Within the valid field the image coordinate keeps moving the same way (no fold-back).
    assert np.all(np.diff(u[ok]) > 0)
    behind = np.array([[0.0, -10000.0, 1500.0]])
    assert not cam.in_field(behind)[0]
