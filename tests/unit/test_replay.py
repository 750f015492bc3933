"""The virtual replay clip: playable H.264 at the asked size and rate, contact drawn where it belongs."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import av
import numpy as np
import pytest

from appliance.outputs.replay import ReplayError, ReplayInput, ReplaySettings, render_replay, verdict_text

G = 9810.0
R = 31.5


def _rally(distance_mm: float, verdict: str) -> ReplayInput:
    t = np.linspace(-0.6, 0.4, 101)
    z = np.where(t < 0, R + 2500 * (-t) - 0.5 * G * t * t, R + 1500 * t - 0.5 * G * t * t)
    xyz = np.stack([8000 * t, distance_mm + 300 * t, np.maximum(z, R)], 1)
    t0 = 10**12
    return ReplayInput((t * 1e9).astype(np.int64) + t0, xyz, t0, 0.0, distance_mm, distance_mm,
                       (distance_mm - 7, distance_mm + 7), verdict)


def _frames(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]


@pytest.mark.parametrize("suffix", [".mp4", ".ts"])
def test_clip_is_h264_at_the_asked_size_and_rate(tmp_path: Path, suffix: str) -> None:
    s = ReplaySettings(width=320, height=180, fps=50, slow_factor=0.5, hold_s=0.2)
    res = render_replay(_rally(12.0, "OUT"), tmp_path / f"r{suffix}", s)
    assert res.path.exists() and not list(tmp_path.glob("*.part"))
    # 0.75 s of play at x0.5 = 1.5 s at 50 fps, plus a 0.2 s hold.
    assert res.frames == pytest.approx(1.5 * 50 + 1 + 10, abs=2)
    if shutil.which("ffprobe"):
        out = subprocess.run(
            ["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-of", "json",
             "-show_entries", "stream=codec_name,width,height,r_frame_rate,nb_read_frames", str(res.path)],
            capture_output=True, text=True, check=True, timeout=60,
        )
        st = json.loads(out.stdout)["streams"][0]
        assert (st["codec_name"], st["width"], st["height"], st["r_frame_rate"]) == ("h264", 320, 180, "50/1")
        assert int(st["nb_read_frames"]) == res.frames
    assert len(_frames(res.path)) == res.frames


def test_default_settings_are_1080p50() -> None:
    s = ReplaySettings()
    assert (s.width, s.height, s.fps) == (1920, 1080, 50.0)


def test_contact_mark_in_verdict_colour_at_the_bounce_and_ball_moves(tmp_path: Path) -> None:
    s = ReplaySettings(width=640, height=360, slow_factor=0.5, hold_s=0.2, crf=12)
    res = render_replay(_rally(12.0, "OUT"), tmp_path / "r.mp4", s)
    frames = _frames(res.path)
    held = frames[res.bounce_frame + 2].astype(int)
    u, v = (int(round(c)) for c in res.bounce_px)
    patch = held[v - 4 : v + 5, u - 6 : u + 7]
    # OUT is drawn red (BGR ~ 60, 60, 230): red dominates somewhere on the contact mark.
    assert ((patch[..., 2] - patch[..., 1] > 80)).any()
    # Before the bounce there is no contact mark there yet.
    early = frames[2].astype(int)[v - 4 : v + 5, u - 6 : u + 7]
    assert not ((early[..., 2] - early[..., 1] > 80)).any()
    # The ball moves: consecutive play frames differ, held frames do not.
    assert np.abs(frames[10].astype(int) - frames[20].astype(int)).mean() > 0.05
    assert np.abs(frames[res.bounce_frame + 1].astype(int) - frames[res.bounce_frame + 5].astype(int)).mean() < 1.0


def test_in_and_too_close_are_coloured_differently(tmp_path: Path) -> None:
    s = ReplaySettings(width=320, height=180, slow_factor=1.0, hold_s=0.1, before_s=0.1, after_s=0.05)
    a = render_replay(_rally(-30.0, "IN"), tmp_path / "in.mp4", s)
    b = render_replay(_rally(2.0, "TOO_CLOSE_TO_CALL"), tmp_path / "tc.mp4", s)
    fa, fb = _frames(a.path)[a.bounce_frame + 1], _frames(b.path)[b.bounce_frame + 1]
    assert np.abs(fa.astype(int) - fb.astype(int)).mean() > 0.5
    assert verdict_text("OUT", 12.4) == "OUT by 12 mm"
    assert verdict_text("IN", -3.0) == "IN by 3 mm"
    assert "TOO CLOSE" in verdict_text("TOO_CLOSE_TO_CALL", 1.0)


def test_a_degenerate_trajectory_is_a_typed_error(tmp_path: Path) -> None:
    inp = _rally(5.0, "OUT")
    inp.t_ns, inp.xyz_mm = inp.t_ns[:1], inp.xyz_mm[:1]
    with pytest.raises(ReplayError):
        render_replay(inp, tmp_path / "x.mp4")
