"""`courtside cameras …` end to end against the simulated box (real drivers, fake kernel/USB)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from appliance.cli import main
from hw_mocks.sim_box import UVC_BY_ID

CONFIG = f"""
[[cameras]]
name = "line1"
driver = "v4l2"
address = "{UVC_BY_ID}"
width = 1280
height = 720
fps = 50
exposure_us = 2000
gain_db = 6
"""


def cli(*argv: str, config: str = "/nonexistent/courtside.toml") -> int:
    return main(["--config", config, "cameras", "--sim", *argv])


def test_list_shows_nodes_stable_names_and_usb_speeds(capsys):
    assert cli("list") == 0
    out = capsys.readouterr().out
    assert "/dev/video0    Courtside UVC Camera [uvcvideo" in out
    assert f"stable name: {UVC_BY_ID}" in out
    assert "/dev/video2    Courtside SDI Capture" in out
    assert "button_box 2e8a:0005" in out and "speed=full (12 Mbit/s) → /dev/ttyACM0" in out
    assert "speed=super (5000 Mbit/s) → /dev/video0; 1080p50 YUYV fits" in out


def test_probe_lists_formats_sizes_and_control_ranges(capsys):
    assert cli("probe", "/dev/video0") == 0
    out = capsys.readouterr().out
    assert "YUYV  YUYV 4:2:2: 1280x720, 1920x1080, 640x480" in out
    assert "MJPG  Motion-JPEG (compressed)" in out
    assert "frame rates at current size: 60, 50, 30, 25 fps" in out
    assert "exposure_us" in out and "(range 100..500000 µs step 100)" in out
    assert "(range 0..48 dB step 0.1)" in out


def test_set_prints_the_applied_values(capsys):
    assert cli("set", "/dev/video0", "--shutter", "1/500", "--gain", "6dB", "--fps", "25") == 0
    out = capsys.readouterr().out
    assert "shutter: asked 1/500 s (2000 µs) → applied 1/500 s (2000 µs)" in out
    assert "gain: asked 6 dB → applied 6 dB" in out
    assert "frame rate: asked 25 fps → applied 25 fps" in out
    assert cli("set", "/dev/video0", "--shutter", "2049us") == 0
    assert "applied 1/500 s (2000 µs)  (rounded by -49)" in capsys.readouterr().out


def test_set_out_of_range_fails_with_the_range(capsys):
    assert cli("set", "/dev/video0", "--shutter", "1s") == 69
    err = capsys.readouterr().err
    assert "exposure_us=1e+06 is out of range" in err and "allowed 100..500000 µs" in err
    assert cli("set", "/dev/video0", "--shutter", "fast") == 2


def test_grab_writes_pngs_and_metadata(tmp_path, capsys):
    out = tmp_path / "g"
    assert cli("grab", "/dev/video0", "-n", "3", "--out", str(out)) == 0
    meta = json.loads((out / "frames.json").read_text())
    frames = meta["frames"]
    assert [f["seq"] for f in frames] == [0, 1, 2]
    assert all(b["t_ns"] > a["t_ns"] for a, b in zip(frames, frames[1:]))
    img = cv2.imread(str(out / frames[0]["file"]), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (720, 1280) and 10 < img.mean() < 250  # the court, not a blank frame
    assert meta["camera"]["pixel_format"] == "YUYV" and meta["stats"]["frames_dropped"] == 0
    assert "3 frames from video0" in capsys.readouterr().out


def test_grab_splits_interlaced_fields(tmp_path):
    out = tmp_path / "f"
    assert cli("grab", "/dev/video2", "-n", "4", "--split-fields", "--out", str(out)) == 0
    frames = json.loads((out / "frames.json").read_text())["frames"]
    assert [f["field"] for f in frames] == ["top", "bottom", "top", "bottom"]
    assert all(f["height"] == 540 for f in frames)
    gaps = [b["t_ns"] - a["t_ns"] for a, b in zip(frames, frames[1:])]
    assert gaps == [20_000_000] * 3  # 50 fields/s from 1080i50
    assert cv2.imread(str(out / frames[0]["file"]), cv2.IMREAD_GRAYSCALE).shape == (540, 1920)


def test_configured_camera_by_name_gets_its_configured_controls(tmp_path):
    cfg = tmp_path / "courtside.toml"
    cfg.write_text(CONFIG)
    out = tmp_path / "c"
    assert cli("grab", "line1", "-n", "2", "--out", str(out), config=str(cfg)) == 0
    frames = json.loads((out / "frames.json").read_text())["frames"]
    assert {(f["exposure_us"], f["gain_db"]) for f in frames} == {(2000.0, 6.0)}
    assert frames[1]["t_ns"] - frames[0]["t_ns"] == pytest.approx(20e6, abs=1000)


def test_unknown_camera_name_lists_the_configured_ones(tmp_path, capsys):
    cfg = tmp_path / "courtside.toml"
    cfg.write_text(CONFIG)
    assert cli("probe", "nosuch", config=str(cfg)) == 78
    assert "configured cameras: line1" in capsys.readouterr().err
    assert cli("probe", "nosuch") == 2  # no config and not a path


def test_without_sim_the_product_does_not_import_hw_mocks():
    code = (
        "import sys; from appliance.cli import main; "
        "rc = main(['--config', '/nonexistent.toml', 'cameras', 'list']); "
        "print('RC', rc, 'hw_mocks' in ' '.join(sys.modules))"
    )
    root = Path(__file__).resolve().parents[2]
    res = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=60)
    assert "RC 0 False" in res.stdout, res.stdout + res.stderr


def test_factory_builds_each_driver_lazily():
    from appliance.config import CameraConfig
    from appliance.errors import ConfigError
    from drivers.factory import make_camera
    from drivers.v4l2 import V4L2Camera

    cam = make_camera(CameraConfig(name="a", driver="v4l2", address="/dev/video0", gain_db_per_unit=0.5, field_split=True))
    assert isinstance(cam, V4L2Camera) and cam.gain_db_per_unit == 0.5 and cam.field_split
    with pytest.raises(ConfigError, match="unknown driver"):
        make_camera(CameraConfig(name="a", driver="usb"))


def test_mock_camera_from_config_through_the_cli(tmp_path):
    pytest.importorskip("hw_mocks.camera")
    cfg = tmp_path / "courtside.toml"
    cfg.write_text('[[cameras]]\nname = "sim1"\ndriver = "mock"\nexposure_us = 1000\ngain_db = 3\n[cameras.sim]\npreset = "rally"\nseed = 2\n')
    out = tmp_path / "m"
    assert main(["--config", str(cfg), "cameras", "grab", "sim1", "-n", "2", "--out", str(out)]) == 0
    meta = json.loads((out / "frames.json").read_text())
    assert meta["camera"]["driver"] == "mock"
    assert [(f["exposure_us"], f["gain_db"]) for f in meta["frames"]] == [(1000.0, 3.0)] * 2
    assert cv2.imread(str(out / "frame_0000.png"), cv2.IMREAD_GRAYSCALE).shape == (720, 1280)


def test_an_ip_address_is_an_aravis_camera_left_as_it_is():
    import argparse

    from drivers.cli_cameras import resolve_camera
    from drivers.factory import make_camera

    cfg = resolve_camera(argparse.Namespace(config="/nonexistent.toml"), "192.168.50.10")
    assert cfg.driver == "aravis" and cfg.address == "192.168.50.10"
    cam = make_camera(cfg, apply_controls=False)  # constructing it touches no network
    assert cam.driver == "aravis" and cam.fps is None and cam.exposure_us is None and cam.gain_db is None
