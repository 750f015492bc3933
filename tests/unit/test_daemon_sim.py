"""The daemon's simulated hardware: installer-like calibration of a mock camera, one MockCamera per
name across reopens on one world clock, and the rally's truth on the sensor clock."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from appliance.analysis.calibration import load_calibration
from appliance.config import CameraConfig, SimConfig
from appliance.daemon.sim import SimCameras, ball_seen, sim_world, write_sim_calibration


def _cam(view: str = "a", seed: int = 2) -> CameraConfig:
    return CameraConfig(name=view, driver="mock", width=640, height=360, fps=50.0,
                        sim=SimConfig("rally", seed, view, 2.5))


@pytest.fixture(scope="module")
def world_a():
    return sim_world(_cam("a"))


def test_calibration_is_estimated_from_noisy_marks_not_copied_from_the_true_pose(tmp_path: Path, world_a) -> None:
    cal = write_sim_calibration(_cam("a"), tmp_path / "calib.json", world=world_a)
    loaded = load_calibration(tmp_path / "calib.json")
    true_cam = world_a.camera
    assert loaded.image_size == (640, 360)
    assert 0.3 < cal.rms_px < 1.0  # 0.5 px clicks leave about that much
    # Close to the truth, but estimated: the pose differs from the simulated camera's.
    true_center = -true_cam.R.T @ np.asarray(true_cam.tvec, float).ravel()
    err_mm = float(np.linalg.norm(loaded.camera_center_mm - true_center))
    assert 0.0 < err_mm < 150.0, err_mm
    pts = np.array([[x, y, 0.0] for x in (1000.0, 4500.0, 8000.0) for y in (-200.0, 0.0, 200.0)])
    assert np.abs(loaded.project(pts) - true_cam.project(pts)).max() < 2.0
    # Another seed of clicks gives another (still good) calibration.
    other = write_sim_calibration(_cam("a"), tmp_path / "calib2.json", seed=1, world=world_a)
    assert not np.allclose(other.tvec, cal.tvec)


def test_each_camera_of_a_rally_gets_its_own_calibration_errors() -> None:
    from appliance.daemon.sim import calibration_rng

    a, b = calibration_rng(_cam("a")).normal(size=8), calibration_rng(_cam("b")).normal(size=8)
    assert not np.allclose(a, b)  # independent clicks and board errors, as two real calibrations
    assert np.allclose(a, calibration_rng(_cam("a")).normal(size=8))  # and the same ones on every run


def test_one_mock_camera_per_name_across_reopens_on_one_world_clock() -> None:
    sim = SimCameras(world_t0_ns=123_000_000_000, buffers=8)
    a1 = sim.opener(_cam("a"))
    assert sim.opener(_cam("a")) is a1  # a reopen gets the same camera back, its world goes on
    assert a1.world_t0_ns == 123_000_000_000 and a1._buffers == 8
    a1.open()
    a1.start()
    frame = a1.read(timeout_s=2.0)
    a1.stop()
    a1.close()
    assert frame.meta["world_t_ns"] == frame.t_ns - 123_000_000_000


def test_origin_defaults_to_the_first_camera_made_and_truth_maps_onto_the_sensor_clock(world_a) -> None:
    sim = SimCameras()
    sim._cams["a"] = type("Stub", (), {"world": world_a})()  # the world alone; no camera needed here
    sim._t0 = 5_000_000_000
    period_ns = int(2.5e9)
    got = sim.bounces(5_000_000_000, 5_000_000_000 + 4 * period_ns)
    assert len(got) == 4  # one first contact per shot
    flights = world_a.flights_between(0.0, 10.0)
    for b, f in zip(got, flights):
        assert b.t_ns - 5_000_000_000 == int(round(f.bounces[0].t_s * 1e9))
        assert b.distance_to_line_mm == pytest.approx(f.bounces[0].y_mm)
        assert abs(b.distance_to_line_mm) <= 200.0  # the rally aims at the line
        assert b.seen_by == (("a",) if ball_seen(world_a, f, f.bounces[0].t_s) else ())


def test_without_a_configured_origin_every_camera_shares_the_first_ones() -> None:
    from drivers.base import monotonic_ns

    sim = SimCameras()
    assert sim.world_t0_ns is None
    before = monotonic_ns()
    a = sim.opener(_cam("a"))
    b = sim.opener(_cam("b"))
    assert before <= a.world_t0_ns <= monotonic_ns()
    assert b.world_t0_ns == a.world_t0_ns == sim.world_t0_ns


def test_the_mock_sensor_holds_the_configured_buffers_unless_the_registry_says_otherwise() -> None:
    import dataclasses

    assert SimCameras().opener(dataclasses.replace(_cam("a"), buffers=48))._buffers == 48
    assert SimCameras().opener(_cam("a"))._buffers == 32  # the config's default


def test_the_simulated_button_box_removes_the_directory_it_made_for_its_link(tmp_path: Path) -> None:
    import os

    from appliance.daemon.sim import SimButtonBridge

    class Bridge:  # the real ButtonBridge is tested against the box elsewhere
        def __init__(self, port: str) -> None:
            self.port = port

        def start(self) -> None: ...

        def stop(self) -> None: ...

    sim = SimButtonBridge(Bridge)
    link_dir = os.path.dirname(sim.bridge.port)
    sim.start()
    assert os.path.exists(sim.bridge.port)  # the box's tty link, which the bridge opens
    sim.stop()
    assert not os.path.exists(link_dir)
    given = SimButtonBridge(Bridge, str(tmp_path))  # a directory it was given stays
    given.start()
    given.stop()
    assert tmp_path.is_dir()
