"""line_check: where the painted line lies against the calibration, on rendered court frames."""

from __future__ import annotations

import dataclasses
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.analysis.line_check import check_line

SEED = 1000


@pytest.fixture(scope="module")
def court():
    """A begira scene (720p, a player passing), its calibration from 0.5 px clicks, and the frames
    it records as calibrated and after its mount tipped 0.1 degrees either way."""
    from bench.accuracy import SEEN_S, calibrate_case
    from hw_mocks.presets import make_world
    from hw_mocks.render import render_frames
    from hw_mocks.scene import CourtWorld

    world = make_world("begira", SEED, players=1, seen_s=SEEN_S)
    cal = calibrate_case(world, np.random.default_rng(SEED))
    t0 = world.bounces()[0].t_ns
    ts = [t0 + i * 20_000_000 for i in range(-75, 100, 35)]  # 5 frames over 3.5 s, the ball and player moving
    frames = {0.0: render_frames(world, ts)[0]}
    for deg in (0.1, -0.1):
        knocked = CourtWorld(dataclasses.replace(world.config, camera=world.camera.tilted(deg)))
        frames[deg] = render_frames(knocked, ts)[0]
    return world, cal, frames


def test_a_camera_as_calibrated_finds_its_line_where_the_calibration_puts_it(court) -> None:
    world, cal, frames = court
    lc = check_line(cal, frames[0.0], world.config.line_width_mm)
    assert lc.edges >= 80 and lc.tried >= lc.edges
    assert abs(lc.offset_mm) < 2.0, lc  # the calibration's own error at the line: under a millimetre or two
    assert lc.spread_mm < 6.0


def test_a_knocked_camera_shows_its_line_off_by_what_its_calls_would_be_off(court) -> None:
    world, cal, frames = court
    down = check_line(cal, frames[0.1], world.config.line_width_mm)
    up = check_line(cal, frames[-0.1], world.config.line_width_mm)
    # 0.1 degree is ~1.4 px across the line here: ~13 mm on the court, opposite ways
    assert 8.0 < abs(down.offset_mm) < 20.0 and 8.0 < abs(up.offset_mm) < 20.0, (down, up)
    assert np.sign(down.offset_mm) == -np.sign(up.offset_mm)
    assert 1.0 < abs(down.offset_px) < 2.0


def test_one_frame_does_as_well_and_a_picture_without_the_line_says_nothing(court) -> None:
    world, cal, frames = court
    one = check_line(cal, frames[0.0][0], world.config.line_width_mm)
    assert one.offset_mm is not None and abs(one.offset_mm) < 3.0
    flat = np.full_like(np.asarray(frames[0.0][0], np.float32), 80.0)
    blank = check_line(cal, flat + np.random.default_rng(0).normal(0, 2, flat.shape), world.config.line_width_mm)
    assert blank.offset_mm is None and blank.edges < 8 and blank.to_json()["offset_mm"] is None


def test_the_daemon_announces_a_moved_camera_once_and_when_it_is_back() -> None:
    from appliance.daemon.supervisor import Supervisor

    said, events, emitted = [], [], []
    sup = SimpleNamespace(_lock=threading.Lock(), _lines={}, _moved={}, _announce=said.append,
                          _append_event=events.append, _emit=lambda kind, body: emitted.append(kind))
    for call, off in ((1, 0.8), (2, -14.0), (3, -15.2), (4, None), (5, 0.3)):
        Supervisor._on_line_check(sup, call, {"cameras": {"a": {"offset_mm": off, "edges": 90}}, "limit_mm": 5.0})
        if call == 3:
            assert sup._moved == {"a": -15.2}
    assert said == ["camera a: the line lies -14 mm from where its calibration puts it (seen in #2): the camera may "
                    "have moved, and its calls with it; check it with courtside calibrate check and calibrate it again",
                    "camera a: the line is back where its calibration puts it (+0.3 mm in #5)"]
    assert [e["id"] for e in events] == [1, 2, 3, 4, 5] and emitted == ["line_check"] * 5
    assert sup._lines["a"] == {"offset_mm": 0.3, "edges": 90, "id": 5, "seen": "#5"} and sup._moved == {}
    # between calls (the live recording): the line is said with the time it was seen
    Supervisor._on_line_check(sup, None, {"cameras": {"a": {"offset_mm": 9.0}}, "limit_mm": 5.0, "wall_time": 0.0})
    assert said[-1].startswith("camera a: the line lies +9 mm from where its calibration puts it (seen at ")
    assert "id" not in events[-1] and events[-1]["wall_time"] == 0.0


def test_calibrate_check_tells_the_installer_where_the_line_lies(court, tmp_path, capsys) -> None:
    import cv2

    from appliance.cli import main

    world, cal, frames = court
    cal.save(tmp_path / "c.json")
    cv2.imwrite(str(tmp_path / "f.png"), np.clip(frames[0.1][0], 0, 255).astype(np.uint8))  # a knocked camera's frame
    assert main(["calibrate", "check", "--calibration", str(tmp_path / "c.json"), str(tmp_path / "f.png"),
                 "--out", str(tmp_path / "o.png")]) == 0
    said = capsys.readouterr().out.splitlines()[-1]
    want = check_line(cal, np.clip(frames[0.1][0], 0, 255).astype(np.uint8), world.config.line_width_mm)
    assert said.startswith(f"the painted line: {want.offset_mm:+.1f} mm from where the calibration puts it"), said
