import json

import cv2
import numpy as np
import pytest

from appliance.analysis.calibration import (
    CalibrationError, Marks, calibrate_from_marks, calibrate_intrinsics, draw_overlay, load_calibration,
    load_marks, parse_board, pose_look_at, Calibration,
)
from synth_bounce import DIST_TRUE, K_TRUE, court_marks, true_camera


def test_pose_and_focal_recovered_from_noisy_marks():
    rng = np.random.default_rng(3)
    cam = true_camera()
    cal = calibrate_from_marks(court_marks(cam, rng))  # no intrinsics given: estimated and refined
    assert cal.refined == ("f", "k1")
    assert np.linalg.norm(cal.camera_center_mm - cam.camera_center_mm) < 40.0
    assert abs(cal.K[0, 0] - K_TRUE[0, 0]) / K_TRUE[0, 0] < 0.01
    assert 0.4 < cal.rms_px < 0.9  # 0.5 px per axis click noise
    # a court point maps back to itself within a few mm in the middle of the view
    p = np.array([[4000.0, 30.0, 0.0]])
    back = cal.image_to_court(cam.project(p))[0]
    assert np.hypot(*(back - p[0, :2])) < 8.0
    assert cal.param_cov is not None and cal.param_cov.shape == (8, 8)
    assert np.all(np.diag(cal.param_cov) > 0)


def test_given_intrinsics_are_refined_on_the_marks():
    rng = np.random.default_rng(4)
    m = court_marks(true_camera(), rng)
    m.K = K_TRUE * np.array([[1.03, 1, 1], [1, 1.03, 1], [1, 1, 1]])  # a 3 % wrong focal length
    m.dist = np.zeros(5)
    cal = calibrate_from_marks(m)
    assert abs(cal.K[0, 0] / K_TRUE[0, 0] - 1) < 0.01
    assert abs(cal.dist[0] - DIST_TRUE[0]) < 0.02
    fixed = calibrate_from_marks(m, refine=(), max_rms_px=50.0)
    assert fixed.rms_px > cal.rms_px


def test_save_load_round_trip(tmp_path):
    cal = calibrate_from_marks(court_marks(true_camera(), np.random.default_rng(5)))
    cal.save(tmp_path / "calib.json")
    data = json.loads((tmp_path / "calib.json").read_text())
    assert data["version"] == 1 and data["image_size"] == [1280, 720]
    for key in ("K", "dist", "R", "tvec", "H_court_to_image", "rms_px", "rms_mm", "created", "param_cov", "marks"):
        assert key in data
    back = load_calibration(tmp_path / "calib.json")
    pts = np.array([[1000.0, 0.0, 0.0], [8000.0, -300.0, 31.5]])
    assert np.allclose(back.project(pts), cal.project(pts), atol=1e-6)
    # H maps court to undistorted pixels
    h = back.H @ np.array([1000.0, 0.0, 1.0])
    assert np.allclose(h[:2] / h[2], back.undistort_px(back.project(pts[:1]))[0], atol=1e-3)


def _marks(court, img):
    return Marks((1280, 720), np.asarray(court, float), np.asarray(img, float))


def test_degenerate_marks_are_refused_with_the_reason(tmp_path):
    good = court_marks(true_camera(), np.random.default_rng(6))
    with pytest.raises(CalibrationError, match="at least 4"):
        calibrate_from_marks(_marks(good.court_mm[:3], good.image_px[:3]))
    line = np.column_stack([np.arange(1000, 9001, 1000.0), np.zeros(9)])
    with pytest.raises(CalibrationError, match="collinear"):
        calibrate_from_marks(_marks(line, true_camera().project(np.column_stack([line, np.zeros(9)]))))
    bad = good.image_px.copy()
    bad[0] = [1400.0, 100.0]
    with pytest.raises(CalibrationError, match="outside"):
        calibrate_from_marks(_marks(good.court_mm, bad))
    bad = good.image_px.copy()
    bad[:6] += 25.0  # mis-clicked marks
    with pytest.raises(CalibrationError, match="reprojection error") as exc:
        calibrate_from_marks(_marks(good.court_mm, bad))
    assert exc.value.hint
    with pytest.raises(CalibrationError, match="1920x1080"):
        calibrate_from_marks(good, expected_image_size=(1920, 1080))
    (tmp_path / "m.json").write_text('{"image_size": [1280, 720]}')
    with pytest.raises(CalibrationError, match="malformed"):
        load_marks(tmp_path / "m.json")


def test_image_size_check_and_coverage():
    cal = calibrate_from_marks(court_marks(true_camera(), np.random.default_rng(7)))
    cal.check_image_size(1280, 720)
    with pytest.raises(CalibrationError, match="another|1280x720"):
        cal.check_image_size(640, 480)
    assert cal.covers(4000.0, 0.0)
    assert not cal.covers(30000.0, 0.0)


def _board_image(rvec, tvec, K, cols=9, rows=6, sq=30.0):
    # Render a chessboard (cols x rows inner corners) seen by a pinhole camera.
    px = 20
    board = np.full(((rows + 3) * px, (cols + 3) * px), 255, np.uint8)
    for r in range(rows + 1):
        for c in range(cols + 1):
            if (r + c) % 2 == 0:
                board[(r + 1) * px:(r + 2) * px, (c + 1) * px:(c + 2) * px] = 0
    # board pixel (bx, by) ↔ board mm ((bx - 2px) * sq/px, …): inner corner (0,0) at pixel (2px, 2px)
    S = np.array([[sq / px, 0, (0.5 - 2 * px) * sq / px], [0, sq / px, (0.5 - 2 * px) * sq / px], [0, 0, 1.0]])
    R = cv2.Rodrigues(rvec)[0]
    Hm = K @ np.column_stack([R[:, 0], R[:, 1], tvec]) @ S
    return cv2.warpPerspective(board, Hm, (640, 480), borderValue=128)


def test_intrinsics_from_chessboard_views():
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    imgs = []
    for eye in ([480, 75, -500], [-240, 75, -500], [120, 435, -500], [120, -285, -500], [400, 350, -450]):
        rv, tv = pose_look_at(eye, [120, 75, 0])
        imgs.append(_board_image(rv, tv, K))
    intr = calibrate_intrinsics(imgs, parse_board("chessboard:9x6:30mm"))
    assert intr.views_used == 5
    assert abs(intr.K[0, 0] - 600.0) < 12.0
    assert intr.rms_px < 0.5
    with pytest.raises(CalibrationError, match="found in 0"):
        calibrate_intrinsics([np.zeros((480, 640), np.uint8)] * 3, parse_board("chessboard:9x6:30mm"))
    with pytest.raises(CalibrationError):
        parse_board("board:9x6")


def test_overlay_draws_the_line_where_it_projects():
    cam = true_camera()
    cal = calibrate_from_marks(court_marks(cam, np.random.default_rng(8)))
    img = draw_overlay(cal, np.zeros((720, 1280), np.uint8))
    u, v = cam.project(np.array([[4500.0, 0.0, 0.0]]))[0]
    patch = img[int(v) - 3:int(v) + 4, int(u) - 3:int(u) + 4]
    assert patch[..., 2].max() > 200  # red outer edge drawn there


def test_calibration_state_says_whether_a_cameras_file_can_measure_its_frames(tmp_path) -> None:
    import json as _json

    from appliance.analysis.calibration import calibration_state

    assert calibration_state("", 1280, 720) == {"state": "none"}
    missing = calibration_state(str(tmp_path / "a.json"), 1280, 720)
    assert missing["state"] == "unusable" and "no calibration file" in missing["error"] and "courtside calibrate" in missing["hint"]
    (tmp_path / "bad.json").write_text("{not json")
    assert calibration_state(str(tmp_path / "bad.json"), 1280, 720)["state"] == "unusable"
    (tmp_path / "odd.json").write_text(_json.dumps({"version": 1}))
    assert calibration_state(str(tmp_path / "odd.json"), 1280, 720)["state"] == "unusable"
    cal = calibrate_from_marks(court_marks(true_camera(), np.random.default_rng(5)))
    cal.save(tmp_path / "good.json")
    ok = calibration_state(str(tmp_path / "good.json"), 1280, 720)
    assert ok["state"] == "ok" and ok["rms_px"] == round(cal.rms_px, 2) and ok["created"] == cal.created
    other = calibration_state(str(tmp_path / "good.json"), 640, 360)  # the camera records another size
    assert other["state"] == "unusable" and "1280x720" in other["error"] and "640x360" in other["error"]


def test_config_check_warns_of_a_calibration_that_cannot_measure_its_camera(tmp_path, capsys) -> None:
    from appliance.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[[cameras]]\nname = "a"\ndriver = "mock"\ncalibration = "{tmp_path}/a.json"\n'
                   f'[recording]\ndir = "{tmp_path}/rec"\n[outputs]\ndir = "{tmp_path}/out"\nmax_mb = 10\n')
    assert main(["config", "check", str(cfg)]) == 0  # the box records without it
    out = capsys.readouterr().out
    assert f"warning: camera a: its calls cannot be measured: no calibration file at {tmp_path}/a.json" in out
