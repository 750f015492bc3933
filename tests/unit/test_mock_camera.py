"""MockCamera: timestamps, controls and read-back, drops, unplug/replug, stalls."""

import time

import numpy as np
import pytest

from drivers.base import CameraLost, CameraUnavailable, ControlOutOfRange, FrameTimeout, monotonic_ns
from hw_mocks.camera import MockCamera
from hw_mocks.presets import make_world

W, H = 320, 180


@pytest.fixture(scope="module")
def world():
    return make_world("begira", 2, width=W, height=H)


def _sim(world, **kw) -> MockCamera:
    cam = MockCamera(world, realtime=False, **kw)
    cam.open()
    cam.start()
    return cam


def test_simulated_timestamps_and_world_time(world):
    cam = _sim(world, world_t0_ns=5_000_000_000, world_start_s=1.0)
    frames = [cam.read() for _ in range(5)]
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4]
    assert np.all(np.diff([f.t_ns for f in frames]) == 20_000_000)
    assert frames[0].t_ns == 6_000_000_000 and cam.world_time_ns(frames[0].t_ns) == 1_000_000_000
    f = frames[2]
    assert f.meta["world_t_ns"] == f.t_ns - cam.world_t0_ns
    assert f.gray.shape == (H, W) and f.gray.dtype == np.uint8
    assert (f.exposure_us, f.gain_db) == (2000.0, 6.0)
    assert cam.stats().frames_delivered == 5 and cam.stats().frames_dropped == 0
    info = cam.info()
    assert info.driver == "mock" and (info.width, info.height) == (W, H)


def test_realtime_stream_at_the_frame_rate(world):
    cam = MockCamera(world, fps=50.0)
    cam.open()
    cam.start()
    t_start = time.monotonic()
    frames = [cam.read(timeout_s=1.0) for _ in range(12)]
    elapsed = time.monotonic() - t_start
    now = monotonic_ns()
    assert np.all(np.diff([f.t_ns for f in frames]) == 20_000_000)
    assert 0.2 < elapsed < 1.5
    # t_ns is mid-exposure on CLOCK_MONOTONIC: in the past, not by much
    assert 0 < now - frames[-1].t_ns < 200_000_000
    assert frames[0].meta["world_t_ns"] == frames[0].t_ns - cam.world_t0_ns
    cam.stop()
    cam.close()


def test_a_mock_slow_to_render_loses_no_frame_a_real_sensor_would_have_kept(world, monkeypatch):
    """The mock renders on the host's CPU, a real sensor never does: frames the reader would have
    had in time from a real camera are not lost because the mock was slow to draw them. The
    reader's own delays still lose frames (test above), and the mock says how late it ran."""
    cam = MockCamera(world, fps=50.0, buffers=2)
    render = world.render

    def slow(*a, **kw):
        time.sleep(0.03)  # 1.5 frame periods a frame: the ring of 2 would overflow within 4 frames
        return render(*a, **kw)

    monkeypatch.setattr(world, "render", slow)
    cam.open()
    cam.start()
    seqs = [cam.read().seq for _ in range(12)]
    assert seqs == list(range(12)) and cam.stats().frames_dropped == 0
    late = cam.stats().extra  # each frame ≥ 10 ms later than the one before
    assert late["render_late_ms"] >= 11 * 10.0 and late["render_late_max_ms"] >= late["render_late_ms"]
    time.sleep(0.25)  # ... but a reader that is away loses what the ring cannot hold
    f = cam.read()
    assert f.seq >= 12 + 10 and cam.stats().frames_dropped == f.seq - 12
    cam.close()


def test_slow_reader_loses_frames_as_gaps(world):
    cam = MockCamera(world, fps=50.0, buffers=2)
    cam.open()
    cam.start()
    cam.read()
    time.sleep(0.25)
    f = cam.read()
    assert f.seq >= 10
    assert cam.stats().frames_dropped == f.seq - 1
    cam.close()


def test_controls_bounds_and_read_back(world):
    cam = _sim(world)
    c = cam.controls
    assert c.set("exposure_us", 1000.4) == 1000.0
    assert c.set("gain_db", 3.14159) == pytest.approx(3.1)
    with pytest.raises(ControlOutOfRange) as ei:
        c.set("gain_db", 40.0)
    assert ei.value.allowed.maximum == 24.0 and ei.value.hint
    with pytest.raises(ControlOutOfRange):
        c.set("exposure_us", 30_000.0)  # longer than a 50 fps frame
    f = cam.read()
    assert (f.exposure_us, f.gain_db) == (1000.0, pytest.approx(3.1))
    # raising the frame rate shortens a too-long shutter
    c.set("exposure_us", 19_000.0)
    assert c.set("frame_rate_hz", 100.0) == 100.0
    assert c.get("exposure_us") <= 10_000.0
    a, b = cam.read(), cam.read()
    assert b.t_ns - a.t_ns == 10_000_000


def test_exposure_and_gain_change_the_image(world):
    cam = _sim(world)
    dark = cam.read().gray.astype(float)
    cam.controls.set("gain_db", 12.0)
    bright = cam.read().gray.astype(float)
    assert bright.mean() / dark.mean() == pytest.approx(10 ** (6 / 20), rel=0.05)
    cam.controls.set("gain_db", 6.0)
    cam.controls.set("exposure_us", 1000.0)
    short = cam.read().gray.astype(float)
    assert short.mean() / dark.mean() == pytest.approx(0.5, rel=0.05)


def test_control_latency(world):
    cam = _sim(world, control_latency_frames=2)
    cam.read()
    cam.controls.set("exposure_us", 500.0)
    seen = [cam.read().exposure_us for _ in range(3)]
    assert seen == [2000.0, 2000.0, 500.0]


def test_injected_drop(world):
    cam = _sim(world)
    cam.read()
    cam.inject_drop(3)
    f = cam.read()
    assert f.seq == 4 and cam.stats().frames_dropped == 3


def test_unplug_and_replug(world):
    cam = _sim(world)
    cam.read()
    cam.read()
    cam.unplug()
    with pytest.raises(CameraLost):
        cam.read()
    cam.close()
    with pytest.raises(CameraUnavailable) as ei:
        cam.open()
    assert ei.value.exit_code == 69 and ei.value.hint
    cam.replug()
    cam.open()
    cam.start()
    assert cam.read().seq == 0  # a reopened device restarts its sequence


def test_stall_simulated_and_realtime(world):
    cam = _sim(world)
    cam.read()
    cam.inject_stall(0.5)
    with pytest.raises(FrameTimeout):
        cam.read(timeout_s=0.2)
    assert cam.read().seq == 1 + 25
    rt = MockCamera(world)
    rt.open()
    rt.start()
    rt.read()
    rt.inject_stall(0.3)
    t0 = time.monotonic()
    with pytest.raises(FrameTimeout):
        rt.read(timeout_s=0.1)
    assert time.monotonic() - t0 >= 0.09
    f = rt.read(timeout_s=1.0)
    assert f.t_ns >= monotonic_ns() - 100_000_000 and cam.stats().errors == 0
    rt.close()


def test_unstarted_camera_does_not_read(world):
    cam = MockCamera(world, realtime=False)
    with pytest.raises(CameraUnavailable):
        cam.read()
    cam.open()
    with pytest.raises(CameraUnavailable):
        cam.read()
