"""The daemon's measurement of one camera hands the measurement each frame's own exposure from the
recording's index (the track refinement models blur as velocity × exposure)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import appliance.analysis.measure as measure
import appliance.recording.reader as reader
from appliance.config import CameraConfig, Config
from appliance.daemon import pipeline
from appliance.daemon.analysis_worker import AnalysisJob
from appliance.recording.index import IndexRecord
from appliance.recording.reader import DecodedFrame


def _decoded(exposures: list[float]) -> list[DecodedFrame]:
    gray = np.zeros((36, 64), np.uint8)
    return [DecodedFrame(gray, IndexRecord(k, k * 1800, 10**9 + k * 20_000_000, 0, 0, 0, k == 0, e, 6.0))
            for k, e in enumerate(exposures)]


class _Cal:
    def check_image_size(self, w: int, h: int) -> None:
        pass


class _Detector:
    def detect(self, frames):
        return [[] for _ in frames]


@pytest.mark.parametrize("exposures, want", [
    ([2000.0, 2000.0, 1000.0, 1000.0], [2000.0, 2000.0, 1000.0, 1000.0]),  # `shutter` applied mid-window
    ([2000.0, 0.0, 1000.0, 1000.0], [2000.0, 1000.0, 1000.0, 1000.0]),  # a repaired record: the median
    ([0.0, 0.0, 0.0, 0.0], None),  # nothing known: the refinement is skipped
])
def test_each_frame_is_measured_with_its_own_exposure(monkeypatch, tmp_path: Path, exposures, want) -> None:
    seen: dict[str, Any] = {}

    def fake_measure_detections(dets, t_ns, cal, court, method, params, timings, frames=None, exposure_us=None, pool=None,
                                centre_net=None):
        seen.update(exposure_us=exposure_us, t_ns=list(t_ns), n=len(dets), frames=frames, centre_net=centre_net)
        return measure.Measurement(verdict="NO_BOUNCE", bounce=None, reason="no_ball", timings_ms=timings)

    monkeypatch.setattr(reader, "follow_extract", lambda *a, **k: iter(_decoded(exposures)))
    monkeypatch.setattr(measure, "measure_detections", fake_measure_detections)
    monkeypatch.setattr(pipeline, "_calibration", lambda cam: _Cal())
    cam = CameraConfig(name="a", driver="mock", calibration=str(tmp_path / "calib.json"))
    cfg = Config(cameras=[cam])
    cfg.recording.dir = str(tmp_path / "rec")
    job = AnalysisJob(1, 2 * 10**9, "cli", ["a"], 1.0, 0.2, str(tmp_path))
    out = pipeline._measure_camera(cfg, cam, job, lambda: _Detector())
    assert seen["n"] == 4 and seen["t_ns"] == [10**9 + k * 20_000_000 for k in range(4)]
    assert seen["exposure_us"] == want
    assert seen["frames"] is not None and len(seen["frames"]) == 4  # the centre network looks at them, refined or not
    assert seen["centre_net"] is None  # this detector has none
    assert out["refined"] is False  # the fake measurement ran no refinement, and the record says so
    cfg.analysis.refine_track = False  # switched off in the config: no exposure, no refinement
    pipeline._measure_camera(cfg, cam, job, lambda: _Detector())
    assert seen["exposure_us"] is None and seen["frames"] is not None


def _fit(t_ns: int, d_mm: float, sigma_mm: float = 5.0) -> Any:
    from appliance.analysis.bounce import BounceFit

    return BounceFit(t_ns, 0, 5000.0, d_mm, d_mm, sigma_mm, sigma_mm, 1.0, (d_mm - 2 * sigma_mm, d_mm + 2 * sigma_mm),
                     np.zeros(3), np.zeros(3), 0.5, 10, 10)


@pytest.mark.parametrize("second_finds_first", [True, False])
def test_the_call_is_on_the_last_bounce_before_the_press(monkeypatch, second_finds_first: bool) -> None:
    """A rally's next bounce inside the window after the press is not the operator's: the window
    is measured again up to that contact, and the bounce before the press is called."""
    from appliance.analysis.measure import CourtGeometry

    t = [10**9 + k * 20_000_000 for k in range(40)]
    press = t[25]
    first, later = _fit(t[15], 60.0), _fit(t[32] + 3_000_000, -1500.0)
    calls: list[int] = []

    def fake(dets, t_ns, cal, court, method, params, timings, frames=None, exposure_us=None, pool=None, centre_net=None):
        calls.append(len(dets))
        assert len(t_ns) == len(dets) and (exposure_us is None or len(exposure_us) == len(dets))
        assert frames is not None and len(frames) == len(dets)  # cut with the detections
        if len(calls) == 1:  # the whole window: its last bounce is after the press
            return measure.Measurement("IN", later, [first, later], timings_ms=timings)
        if second_finds_first:
            return measure.Measurement("OUT", first, [first], timings_ms=timings)
        return measure.Measurement("NO_BOUNCE", None, [], reason="no_bounce", timings_ms=timings)

    monkeypatch.setattr(measure, "measure_detections", fake)
    frames = [np.zeros((36, 64), np.uint8)] * 40
    timings: dict[str, float] = {}
    m = pipeline.measure_window(frames, t, [2000.0] * 40, _Cal(), CourtGeometry(), "ballistic", _Detector(), press, timings)
    assert calls == [40, 32]  # measured again on the frames before the later contact only
    if second_finds_first:
        assert m.bounce is first and m.verdict == "OUT" and "remeasure" in m.timings_ms and "detect" in m.timings_ms
    else:
        assert m.bounce is later  # nothing better before the press: the measurement's own call stands


def test_the_by_hand_commands_measure_the_calibrated_cameras_together(tmp_path: Path) -> None:
    import shlex
    from types import SimpleNamespace

    from appliance.cli import build_parser
    from appliance.config import parse_config
    from appliance.daemon.supervisor import Supervisor, TriggerRecord

    cams = [{"name": "a", "calibration": "/cal/a.json"}, {"name": "b", "calibration": "/cal/b.json"},
            {"name": "wide"}]  # not calibrated: cut, not measured
    cfg = parse_config({"cameras": [dict(c, driver="mock") for c in cams], "outputs": {"dir": str(tmp_path)}})
    hint = Supervisor._window_by_hand(SimpleNamespace(cfg=cfg), TriggerRecord(7, 123_456_789_000, "button"),
                                      press_wall_s=1.8e9)
    steps = [shlex.split(s) for s in hint["commands"].split("; ")]
    assert [s[:3] for s in steps[:3]] == [["courtside", "clip", n] for n in ("a", "b", "wide")]
    (measure,) = steps[3:]
    args = build_parser("measure").parse_args(measure[1:])
    assert args.clip == [str(tmp_path / "trigger_000007_a.ts"), str(tmp_path / "trigger_000007_b.ts")]
    assert args.calibration == ["/cal/a.json", "/cal/b.json"]
    assert args.report == str(tmp_path / "trigger_000007.png") and args.replay == str(tmp_path / "trigger_000007.mp4")
    # the call on the last bounce before the press, with the court settings the daemon would use
    assert args.press_ns == 123_456_789_000 and args.method == cfg.analysis.method
    assert (args.ball_diameter_mm, args.line_width_mm) == (cfg.court.ball_diameter_mm, cfg.court.line_width_mm)


def test_a_calls_window_is_kept_with_its_calibration_and_the_command_that_measures_it_again(tmp_path: Path) -> None:
    import shlex

    from appliance.cli import build_parser
    from appliance.config import parse_config
    from appliance.recording.index import read_index
    from appliance.recording.synthetic import record_synthetic

    t0 = 10**12
    rec_dir, out = tmp_path / "rec", tmp_path / "events of today"  # a space: the command quotes its paths
    out.mkdir()
    for cam in ("a", "wide"):
        record_synthetic(rec_dir, seed=1, n_frames=250, camera=cam, t0_ns=t0)  # 5 s at 50 fps
    (tmp_path / "a.json").write_text('{"version": 1}')
    cams = [{"name": "a", "calibration": str(tmp_path / "a.json")}, {"name": "b", "calibration": str(tmp_path / "a.json")},
            {"name": "wide"}]  # b: configured, nothing recorded; wide: recorded, not calibrated
    cfg = parse_config({"cameras": [dict(c, driver="mock") for c in cams], "recording": {"dir": str(rec_dir)},
                        "outputs": {"dir": str(out)}, "court": {"line_touch": "out", "contact_radius_mm": 10}})
    press = t0 + 3 * 10**9
    job = AnalysisJob(12, press, "button", ["a", "b", "wide"], 1.0, 0.5, str(out))
    msg = pipeline.keep_window(cfg, job, ["a", "b", "wide"], out, "000012")

    assert msg["stage"] == "window"
    assert msg["clips"] == {"a": str(out / "000012_a.ts"), "wide": str(out / "000012_wide.ts")}
    assert msg["calibrations"] == {"a": str(out / "000012_a.calibration.json")}
    assert (out / "000012_a.calibration.json").read_text() == '{"version": 1}'  # as measured, whatever comes later
    assert "b" in msg["errors"] and "no recorded frames" in msg["errors"]["b"]
    for cam in ("a", "wide"):
        t_ns = read_index(out / f"000012_{cam}.idx").records["t_ns"]
        # the window's frames (from the keyframe before it, which its first frames decode from)
        assert t_ns[0] <= press - 10**9 and t_ns[0] > press - 10**9 - int(cfg.recording.gop_s * 1e9) - 20_000_000
        assert abs(int(t_ns[-1]) - (press + 5 * 10**8)) <= 20_000_000
    args = build_parser("measure").parse_args(shlex.split(msg["measure"])[1:])
    assert args.clip == [str(out / "000012_a.ts")] and args.calibration == [str(out / "000012_a.calibration.json")]
    assert (args.line_touch, args.contact_radius_mm, args.method, args.press_ns) == ("out", 10.0, "ballistic", press)
    # the defaults need no flag; the analysis settings that change a call are given where they differ
    assert not (args.no_refine or args.no_joint_fit) and args.model is None and args.camera_sync_ms is None
    assert args.centre_model is None


def test_the_measure_command_carries_the_analysis_settings_that_change_a_call() -> None:
    import shlex

    from appliance.cli import build_parser
    from appliance.config import parse_config
    from appliance.daemon.commands import measure_command

    def parsed(analysis: dict[str, Any], clips: list[str]) -> Any:
        cfg = parse_config({"cameras": [{"name": "a", "driver": "mock"}], "analysis": analysis})
        cmd = measure_command(cfg, clips, ["/c/" + c + ".json" for c in clips], 5)
        return build_parser("measure").parse_args(shlex.split(cmd)[1:])

    args = parsed({"model": "/opt/ball v2.onnx", "centre_model": "/opt/centre.onnx", "refine_track": False,
                   "camera_sync_ms": 3.0}, ["a.ts", "b.ts"])
    assert (args.model, args.centre_model, args.no_refine, args.no_joint_fit, args.camera_sync_ms) == \
        ("/opt/ball v2.onnx", "/opt/centre.onnx", True, False, 3.0)
    args = parsed({"joint_fit": False, "camera_sync_ms": 3.0}, ["a.ts", "b.ts"])
    assert args.no_joint_fit and args.camera_sync_ms is None  # no joint fit: no allowance to give
    args = parsed({"joint_fit": False, "camera_sync_ms": 3.0}, ["a.ts"])  # one camera: nothing to fit jointly
    assert not args.no_joint_fit and args.camera_sync_ms is None


def test_a_window_is_not_kept_when_the_config_says_so(monkeypatch, tmp_path: Path) -> None:
    from appliance.config import parse_config

    cfg = parse_config({"cameras": [{"name": "a", "driver": "mock"}], "outputs": {"dir": str(tmp_path), "keep_window": False}})
    assert cfg.outputs.keep_window is False
    kept: list[Any] = []
    monkeypatch.setattr(pipeline, "keep_window", lambda *a: kept.append(a) or {"stage": "window"})
    monkeypatch.setattr(pipeline, "_measure_camera", lambda cfg, cam, job, det: {"camera": cam.name, "frames": 3,
                                                                                 "verdict": "NO_BOUNCE", "reason": "no_ball"})
    msgs = list(pipeline.run_job(AnalysisJob(1, 0, "button", ["a"], 1.0, 0.5, str(tmp_path)), cfg))
    assert [m["stage"] for m in msgs] == ["measured"] and not kept
    cfg.outputs.keep_window = True
    msgs = list(pipeline.run_job(AnalysisJob(2, 0, "button", ["a"], 1.0, 0.5, str(tmp_path)), cfg))
    assert [m["stage"] for m in msgs] == ["measured", "window"] and len(kept) == 1


def test_a_window_that_cannot_be_written_is_named_and_the_call_stands(monkeypatch, tmp_path: Path) -> None:
    import appliance.recording.clip as clip
    from appliance.config import parse_config

    def broken(rec_dir, camera, t_from, t_to, path):
        if camera == "a":
            raise OSError(28, "No space left on device", str(path))
        raise RuntimeError("muxer failed")

    monkeypatch.setattr(clip, "write_clip", broken)
    cfg = parse_config({"cameras": [{"name": n, "driver": "mock"} for n in ("a", "b")], "outputs": {"dir": str(tmp_path)}})
    msg = pipeline.keep_window(cfg, AnalysisJob(3, 10**12, "button", ["a", "b"], 1.0, 0.5, str(tmp_path)), ["a", "b"],
                               tmp_path, "000003")
    assert msg["stage"] == "window" and msg["clips"] == {} and "measure" not in msg
    assert msg["errors"]["a"].startswith("No space left on device") and "muxer failed" in msg["errors"]["b"]


def test_a_calibration_is_announced_when_it_becomes_unusable_when_its_fault_changes_and_when_it_is_mended() -> None:
    import threading
    from types import SimpleNamespace

    from appliance.daemon.supervisor import Supervisor

    said: list[str] = []
    sup = SimpleNamespace(_lock=threading.Lock(), _calibrations={}, _announce=said.append)
    bad = {"state": "unusable", "path": "/c/a.json", "error": "no calibration file at /c/a.json", "hint": "calibrate"}
    ok = {"state": "ok", "path": "/c/a.json", "rms_px": 0.4, "rms_mm": 3.1, "created": "2026-12-18"}
    for cams in ({"a": bad, "b": {"state": "none"}}, {"a": bad}, {"a": {**bad, "error": "corrupt"}}, {"a": ok}, {"a": ok}):
        Supervisor._on_calibrations(sup, cams)
    assert said == ["camera a: CALLS CANNOT BE MEASURED: no calibration file at /c/a.json (calibrate)",
                    "camera a: CALLS CANNOT BE MEASURED: corrupt (calibrate)",
                    "camera a: calibration usable again (/c/a.json)"]
    assert sup._calibrations == {"a": ok}


def test_the_status_views_show_each_cameras_calibration() -> None:
    from appliance.daemon.backend import calibration_line

    assert calibration_line({"state": "ok", "path": "/c/a.json", "rms_px": 0.4, "rms_mm": 3.1, "created": "2026-12-18"}) \
        == "/c/a.json, RMS 0.4 px, made 2026-12-18"
    assert calibration_line({"state": "none"}).startswith("none (its calls are not measured")
    assert calibration_line({"state": "unusable", "error": "corrupt", "hint": "calibrate"}) == "UNUSABLE: corrupt (calibrate)"
