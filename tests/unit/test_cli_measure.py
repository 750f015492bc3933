"""`courtside measure` end to end on a small synthetic clip; the ONNX detector is replaced by a
classical bright-blob detector so the test exercises decode → track → fit → verdict → JSON/report."""

import json
from fractions import Fraction

import av
import cv2
import numpy as np
import pytest

from appliance.analysis.detector import Detection
from appliance.cli import main
from synth_bounce import BALL_R, H, W, OTHER_END, Shot, calibrated, centres, silhouette_px, true_camera


class BlobDetector:
    def __init__(self, *args, **kwargs):
        pass

    def detect(self, frames, roi=None):
        out = []
        for i, f in enumerate(frames):
            mask = (f > 140).astype(np.uint8)
            n, _, stats, _ = cv2.connectedComponentsWithStats(mask)
            dets = []
            for j in range(1, n):
                x, y, w, h, area = stats[j]
                if area < 4:
                    continue
                patch = np.clip(f[y - 2:y + h + 2, x - 2:x + w + 2].astype(float) - 50.0, 0, None)
                yy, xx = np.mgrid[y - 2:y + h + 2, x - 2:x + w + 2]
                s = patch.sum()
                dets.append(Detection(i, float((xx * patch).sum() / s), float((yy * patch).sum() / s), float(np.sqrt(area / np.pi)), 0.9))
            out.append(dets)
        return out


def _clip(path, shot, n=24, eye=None, phase=0.37, clock_offset_s=0.0, idx=False):
    """A clip of the shot; `idx`: as courtside clip cuts it, PTS 0 at its first frame and the .idx
    beside it saying when that was on the sensor clock (the contact at 5 s), `clock_offset_s` added."""
    cam = true_camera() if eye is None else true_camera(eye)
    t_s = (np.arange(-n // 2, n // 2) + phase) / 50.0
    origin_s = t_s[0] if idx else -1.0
    uv = silhouette_px(cam, centres(shot, t_s))
    r = cam.K[0, 0] * BALL_R / np.linalg.norm(centres(shot, t_s) @ cam.R.T + cam.tvec, axis=1)
    with av.open(str(path), "w", format="mpegts") as out:
        st = out.add_stream("libx264", rate=50)
        st.width, st.height, st.pix_fmt = W, H, "yuv420p"
        st.time_base = st.codec_context.time_base = Fraction(1, 90000)  # as the recorder: frame times to the tick, not the frame
        st.codec_context.options = {"preset": "ultrafast", "crf": "18"}
        for k, (p, rad) in enumerate(zip(uv, r)):
            img = np.full((H, W), 50, np.uint8)
            cv2.circle(img, (int(round(p[0] * 16)), int(round(p[1] * 16))), int(round(rad * 16)), 230, -1, cv2.LINE_AA, shift=4)
            f = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")
            f.pts, f.time_base = int(round((t_s[k] - origin_s + (0.0 if idx else clock_offset_s)) * 90000)), Fraction(1, 90000)
            for pk in st.encode(f):
                out.mux(pk)
        for pk in st.encode():
            out.mux(pk)
    if idx:
        from appliance.recording.index import IndexHeader, IndexRecord, current_boot_id, write_index_file

        base_ns = 5_000_000_000 + int(round((t_s[0] + clock_offset_s) * 1e9))
        recs = [IndexRecord(k, int(round((t - t_s[0]) * 90000)), base_ns + int(round((t - t_s[0]) * 1e9)), 0, 0, 0, k == 0, 2000.0, 0.0)
                for k, t in enumerate(t_s)]
        write_index_file(path.with_suffix(".idx"), IndexHeader(W, H, 50.0, current_boot_id(), base_ns), recs)


@pytest.fixture()
def setup(tmp_path, monkeypatch):
    import appliance.analysis.detector as det

    monkeypatch.setattr(det, "BallDetector", BlobDetector)
    cal = calibrated(np.random.default_rng(31))
    cal.save(tmp_path / "calib.json")
    return tmp_path


def test_measure_json_and_report(setup, capsys):
    clip = setup / "clip.ts"
    _clip(clip, Shot(4000.0, 70.0, np.array([9000.0, 800.0, -5000.0]), np.array([7200.0, 640.0, 3000.0])))
    rc = main(["measure", str(clip), "--calibration", str(setup / "calib.json"), "--json", "--report", str(setup / "r.png"),
               "--ball-diameter-mm", str(2 * BALL_R)])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["verdict"] == "OUT", doc
    assert abs(doc["bounce"]["distance_to_line_mm"] - 70.0) < 10.0
    assert doc["bounce"]["method"] == "ballistic"
    assert doc["reason"] is None
    assert {"decode", "detect", "track", "fit", "total"} <= set(doc["timings_ms"])
    img = cv2.imread(str(setup / "r.png"))
    assert img is not None and img.shape[0] > 500
    rc = main(["measure", str(clip), "--calibration", str(setup / "calib.json"), "--method", "begira2d"])
    assert rc == 0
    assert "begira2d" in capsys.readouterr().out


def test_measure_writes_the_replay_clip_of_the_bounce_and_refuses_one_without_a_flight(setup, capsys):
    """The daemon's replay, remade from a clip (a clip the daemon could not finish, or one measured by hand)."""
    clip = setup / "clip.ts"
    _clip(clip, Shot(4000.0, -30.0, np.array([9000.0, 800.0, -5000.0]), np.array([7200.0, 640.0, 3000.0])))
    cfg = setup / "c.toml"
    cfg.write_text('[outputs]\nreplay_width = 320\nreplay_height = 180\nreplay_fps = 25.0\n')
    out = setup / "again.mp4"
    rc = main(["measure", str(clip), "--calibration", str(setup / "calib.json"), "--config", str(cfg), "--json",
               "--replay", str(out), "--ball-diameter-mm", str(2 * BALL_R)])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["verdict"] == "IN" and doc["replay"] == str(out)
    with av.open(str(out)) as c:
        st = c.streams.video[0]
        assert (st.codec_context.width, st.codec_context.height) == (320, 180)
        assert sum(1 for _ in c.decode(st)) > 25
    rc = main(["measure", str(clip), "--calibration", str(setup / "calib.json"), "--replay", str(setup / "b.mp4"),
               "--method", "begira2d"])
    err = capsys.readouterr().err
    assert rc == 2 and "ballistic" in err and "Traceback" not in err and not (setup / "b.mp4").exists()
    rc = main(["measure", str(clip), "--calibration", str(setup / "calib.json"), "--replay", str(setup / "c.png")])
    assert rc == 2 and ".mp4 or .ts" in capsys.readouterr().err


def test_measure_errors_never_a_traceback(setup, capsys):
    (setup / "bad.ts").write_bytes(b"not a video at all" * 100)
    rc = main(["measure", str(setup / "bad.ts"), "--calibration", str(setup / "calib.json")])
    err = capsys.readouterr().err
    assert rc != 0 and "cannot decode" in err and "Traceback" not in err
    small = setup / "small.ts"
    with av.open(str(small), "w", format="mpegts") as out:
        st = out.add_stream("libx264", rate=50)
        st.width, st.height, st.pix_fmt = 320, 240, "yuv420p"
        noise = np.random.default_rng(33)
        for i in range(10):
            img = noise.integers(0, 255, (240, 320), dtype=np.uint8)
            f = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")
            f.pts, f.time_base = i * 1800, Fraction(1, 90000)
            for pk in st.encode(f):
                out.mux(pk)
        for pk in st.encode():
            out.mux(pk)
    rc = main(["measure", str(small), "--calibration", str(setup / "calib.json")])
    err = capsys.readouterr().err
    assert rc != 0 and "1280x720" in err and "Traceback" not in err
    rc = main(["measure", str(small), "--calibration", str(setup / "nope.json")])
    assert rc != 0 and "no calibration file" in capsys.readouterr().err


def test_calibrate_cli_writes_and_checks(setup, capsys):
    from synth_bounce import court_marks

    m = court_marks(true_camera(), np.random.default_rng(32))
    (setup / "marks.json").write_text(json.dumps({"image_size": [W, H], "marks": [
        {"court_mm": c.tolist(), "image_px": i.tolist()} for c, i in zip(m.court_mm, m.image_px)]}))
    rc = main(["calibrate", "--marks", str(setup / "marks.json"), "--out", str(setup / "c.json")])
    assert rc == 0 and "RMS" in capsys.readouterr().out
    cv2.imwrite(str(setup / "frame.png"), np.full((H, W), 60, np.uint8))
    rc = main(["calibrate", "check", "--calibration", str(setup / "c.json"), str(setup / "frame.png"), "--out", str(setup / "o.png")])
    assert rc == 0 and cv2.imread(str(setup / "o.png")) is not None
    assert "the painted line: not found well enough" in capsys.readouterr().out  # a blank frame shows no line
    rc = main(["calibrate", "--marks", str(setup / "marks.json"), "--out", str(setup / "c2.json"), "--image-size", "1920x1080"])
    assert rc != 0 and "1920x1080" in capsys.readouterr().err


# ---------------------------------------------------------------------------- the frames' exposure
def _write_idx(path, n, exposures, pts0):
    from appliance.recording.index import IndexHeader, IndexRecord, write_index_file

    recs = [IndexRecord(k, pts0 + k * 1800, 10**9 + k * 20_000_000, 0, 0, 0, k == 0, float(e), 6.0)
            for k, e in zip(range(n), exposures)]
    write_index_file(path, IndexHeader(W, H, 50.0, bytes(16), 10**9), recs)


@pytest.mark.parametrize("pts0", [90_000, 0])  # the clip's own PTS, and an index offset from them
def test_index_exposures_match_decoded_frames_by_pts(tmp_path, pts0):
    from appliance.analysis.cli_measure import index_exposures

    exposures = [1000.0 + 100 * k for k in range(12)]
    exposures[5] = 0.0  # a repaired record: no exposure known
    _write_idx(tmp_path / "c.idx", 12, exposures, pts0)
    # decoded frame times as decode_clip gives them (from the PTS), one frame lost at the end
    t_ns = (np.arange(11) * 1800 + 90_000) * 100_000 // 9
    got = index_exposures(tmp_path / "c.idx", t_ns)
    want = [e if e > 0 else float(np.median([x for x in exposures if x > 0])) for e in exposures[:11]]
    assert got == pytest.approx(want)


def _measure_json(setup, capsys, *extra):
    rc = main(["measure", str(setup / "clip.ts"), "--calibration", str(setup / "calib.json"), "--json",
               "--ball-diameter-mm", str(2 * BALL_R), *extra])
    assert rc == 0
    return json.loads(capsys.readouterr().out)


def test_measure_takes_the_exposure_from_the_index_option_or_config_and_says_when_it_has_none(setup, capsys):
    _clip(setup / "clip.ts", Shot(4000.0, 70.0, np.array([9000.0, 800.0, -5000.0]), np.array([7200.0, 640.0, 3000.0])))
    # no index, no option, no config: measured on the detector's centres, and it says so
    doc = _measure_json(setup, capsys)
    assert doc["exposure"] == {"source": "none", "exposure_us": None, "refined": False}
    assert any("refinement skipped" in n for n in doc["notes"])
    assert "refine" not in doc["timings_ms"]
    # --exposure-us in the units an operator types
    doc = _measure_json(setup, capsys, "--exposure-us", "1/500")
    assert doc["exposure"] == {"source": "option", "exposure_us": 2000.0, "refined": True}
    assert doc["notes"] == [] and "refine" in doc["timings_ms"]
    assert doc["verdict"] == "OUT" and abs(doc["bounce"]["distance_to_line_mm"] - 70.0) < 10.0
    # the configured camera's shutter
    (setup / "c.toml").write_text('[[cameras]]\nname = "a"\ndriver = "mock"\nexposure_us = 1500\n')
    doc = _measure_json(setup, capsys, "--config", str(setup / "c.toml"))
    assert doc["exposure"]["source"] == "config" and doc["exposure"]["exposure_us"] == 1500.0
    assert doc["exposure"]["refined"] is True
    # switched off in the configuration: not refined, and it says why
    (setup / "off.toml").write_text('[[cameras]]\nname = "a"\ndriver = "mock"\n[analysis]\nrefine_track = false\n')
    doc = _measure_json(setup, capsys, "--config", str(setup / "off.toml"), "--exposure-us", "2ms")
    assert doc["exposure"]["refined"] is False and "refine" not in doc["timings_ms"]
    assert any("refine_track = false" in n for n in doc["notes"])
    doc = _measure_json(setup, capsys, "--no-refine", "--exposure-us", "2ms")  # the same from the command line
    assert doc["exposure"]["refined"] is False and any("--no-refine" in n for n in doc["notes"])
    # the index beside the clip wins over both
    _write_idx(setup / "clip.idx", 24, [800.0] * 24, 90_000)
    doc = _measure_json(setup, capsys, "--exposure-us", "2ms", "--config", str(setup / "c.toml"))
    assert doc["exposure"] == {"source": "index", "exposure_us": 800.0, "refined": True}
    # a shutter that cannot be read is a usage error with a hint, not a traceback
    (setup / "clip.idx").unlink()
    rc = main(["measure", str(setup / "clip.ts"), "--calibration", str(setup / "calib.json"), "--exposure-us", "fast"])
    err = capsys.readouterr().err
    assert rc == 2 and "1/500" in err and "Traceback" not in err


def test_two_cameras_clips_are_called_together_as_the_daemon_calls_them(setup, capsys):
    shot = Shot(4500.0, 35.0, np.array([9000.0, 800.0, -5000.0]), np.array([7200.0, 640.0, 3000.0]))
    _clip(setup / "a.ts", shot, idx=True)
    _clip(setup / "b.ts", shot, eye=OTHER_END, phase=0.71, idx=True)
    calibrated(np.random.default_rng(32), OTHER_END).save(setup / "calib_b.json")
    args = ["measure", str(setup / "a.ts"), str(setup / "b.ts"), "--calibration", str(setup / "calib.json"),
            "--calibration", str(setup / "calib_b.json"), "--ball-diameter-mm", str(2 * BALL_R)]
    assert main(args + ["--json", "--report", str(setup / "r.png")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["joint"] is True and doc["joint_refused"] is None, doc["joint_refused"]
    assert sorted(doc["called_by"]) == ["a.ts", "b.ts"] and doc["bounce"]["method"] == "joint"
    assert abs(doc["bounce"]["distance_to_line_mm"] - 35.0) < 10.0
    assert [c["clip"] for c in doc["clips"]] == [str(setup / "a.ts"), str(setup / "b.ts")]
    assert all(c["bounce"]["method"] == "ballistic" for c in doc["clips"])  # each camera's own call beside it
    assert (setup / "r.png").stat().st_size > 0
    # How the cameras are called together, from here on without the refinement (the same choices,
    # at a quarter of the time: the refined measurement is the one above)
    quick = args + ["--no-refine"]
    # the same clip with its clock 6 ms off: the cameras are called by their averaged calls, saying why
    _clip(setup / "late.ts", shot, eye=OTHER_END, phase=0.71, clock_offset_s=0.006, idx=True)
    assert main([quick[0], quick[1], str(setup / "late.ts")] + quick[3:] + ["--json"]) == 0
    late = json.loads(capsys.readouterr().out)
    assert late["joint"] is False and "clock" in late["joint_refused"] and late["bounce"]["method"] == "average"
    # ... which a wider allowance (a daemon's analysis.camera_sync_ms, given by its command) fits jointly
    assert main([quick[0], quick[1], str(setup / "late.ts")] + quick[3:] + ["--json", "--camera-sync-ms", "10"]) == 0
    assert json.loads(capsys.readouterr().out)["joint"] is True
    assert main(quick + ["--json", "--no-joint-fit"]) == 0  # analysis.joint_fit = false: the averaged call
    off = json.loads(capsys.readouterr().out)
    assert off["joint"] is False and off["bounce"]["method"] == "average"
    assert main(args + ["--camera-sync-ms", "0"]) == 2 and "0.01 to 20 ms" in capsys.readouterr().err
    # clips without their .idx: no common clock, so averaged, saying so
    _clip(setup / "bare.ts", shot, eye=OTHER_END, phase=0.71)
    assert main([quick[0], quick[1], str(setup / "bare.ts")] + quick[3:] + ["--json"]) == 0
    bare = json.loads(capsys.readouterr().out)
    assert bare["joint"] is False and any("one clock" in n for n in bare["notes"])
    assert main(quick) == 0
    text = capsys.readouterr().out
    assert "a.ts: " in text and "b.ts: " in text and "one flight fitted to all their centres" in text
    # a clip without its calibration is refused, saying what to give
    assert main(args[:5] + ["--ball-diameter-mm", str(2 * BALL_R)]) == 2
    assert "one --calibration per clip" in capsys.readouterr().err


def test_press_ns_puts_the_trigger_on_each_clips_own_frame_times(setup, capsys, monkeypatch):
    """--press-ns (the trigger's t_trigger_ns) reaches the measurement on the clip's own frame times,
    which its .idx places on the sensor clock; a clip without its .idx is refused, saying why."""
    import appliance.analysis.measure as measure
    from appliance.recording.index import read_index

    shot = Shot(4500.0, 35.0, np.array([9000.0, 800.0, -5000.0]), np.array([7200.0, 640.0, 3000.0]))
    _clip(setup / "a.ts", shot, idx=True)
    seen = []
    real = measure.measure_before_press

    def spy(detections, t_ns, cal, court, method, t_press_ns, *a, **kw):
        seen.append((int(t_ns[0]), t_press_ns))
        return real(detections, t_ns, cal, court, method, t_press_ns, *a, **kw)

    monkeypatch.setattr(measure, "measure_before_press", spy)
    press = 5_000_000_000 + 150_000_000  # 0.15 s after the contact, on the sensor clock
    args = ["measure", str(setup / "a.ts"), "--calibration", str(setup / "calib.json"),
            "--ball-diameter-mm", str(2 * BALL_R), "--json"]
    assert main(args + ["--press-ns", str(press)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert abs(doc["bounce"]["distance_to_line_mm"] - 35.0) < 10.0  # the bounce before the press is called
    (first_t, clip_press), = seen
    first_sensor = int(read_index(setup / "a.idx").records["t_ns"][0])
    assert abs((clip_press - first_t) - (press - first_sensor)) < 20_000  # the same moment, to the PTS tick
    _clip(setup / "bare.ts", shot)
    assert main(["measure", str(setup / "bare.ts")] + args[2:] + ["--press-ns", str(press)]) == 2
    assert "--press-ns needs the .idx beside" in capsys.readouterr().err
