"""A mock camera whose frames render on a sensor process of their own (hw_mocks.render_process)."""

from __future__ import annotations

import functools
import os
import signal

import numpy as np
import pytest

from drivers.base import CameraLost, CameraUnavailable
from hw_mocks.camera import MockCamera
from hw_mocks.presets import make_world

WORLD = functools.partial(make_world, "rally", 2, camera="a", width=320, height=180, period_s=2.5)


@pytest.fixture
def pair():
    """The same world's camera twice: frames rendered in-process, and on a sensor process."""
    plain = MockCamera(WORLD(), name="a", realtime=False, exposure_us=1000, gain_db=3)
    sensed = MockCamera(WORLD(), name="a", realtime=False, exposure_us=1000, gain_db=3, world_factory=WORLD)
    yield plain, sensed
    sensed.shutdown()


def test_frames_from_the_sensor_process_are_the_frames_rendered_in_process(pair):
    plain, sensed = pair
    for cam in pair:
        cam.open()
        cam.start()
    assert sensed.sensor_pid not in (None, os.getpid())
    for i in range(40):  # a shot passes through the image within these 0.8 s
        if i == 20:
            for cam in pair:  # controls reach the sensor process with the frame they apply from
                cam.controls.set("exposure_us", 400)
        a, b = plain.read(), sensed.read()
        assert (a.seq, a.t_ns, a.exposure_us) == (b.seq, b.t_ns, b.exposure_us)
        assert np.array_equal(a.data, b.data), i
        assert b.data.flags.owndata  # the frame is the reader's own, not a view of the shared segment


def test_the_sensor_renders_the_next_frame_while_the_reader_is_away_and_a_skip_still_gets_its_own(pair):
    plain, sensed = pair
    for cam in pair:
        cam.open()
        cam.start()
    sensed.read(), plain.read()
    sensor = sensed._sensor
    # no read pending, yet the process is at work on (or done with) the next frame
    assert sensor._ahead is not None and sensor._ahead[3] == [plain._seed, 1, 0xCA]
    assert sensor._conn.poll(10.0)
    a, b = plain.read(), sensed.read()  # ... which is the frame the next read returns
    assert a.seq == b.seq == 1 and np.array_equal(a.data, b.data)
    for cam in pair:
        cam.inject_drop(3)  # the frame rendered ahead is not the one asked for: the sensor renders that
    a, b = plain.read(), sensed.read()
    assert a.seq == b.seq == 5 and np.array_equal(a.data, b.data)
    sensed.shutdown()  # with a frame ahead in flight
    assert sensed.sensor_pid is None


def test_a_dead_sensor_process_is_a_lost_camera_and_a_reopen_starts_a_new_one(pair):
    _, cam = pair
    cam.open()
    cam.start()
    cam.read()
    first = cam.sensor_pid
    os.kill(first, signal.SIGKILL)
    with pytest.raises(CameraLost, match="sensor process ended"):
        cam.read()
    cam.stop()
    cam.close()
    cam.open()  # as the daemon's watchdog does
    cam.start()
    assert cam.read().data.shape == (180, 320)
    assert cam.sensor_pid not in (None, first)


def test_shutdown_ends_the_process():
    cam = MockCamera(WORLD(), name="a", realtime=False, world_factory=WORLD)
    cam.open()
    pid = cam.sensor_pid
    cam.shutdown()
    assert cam.sensor_pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    cam.close()
    with pytest.raises(CameraUnavailable, match="was stopped"):  # final: none is spawned after it
        cam.open()
    assert cam.sensor_pid is None


def test_without_a_sensor_process_the_frames_render_in_the_reading_thread(monkeypatch, caplog):
    from multiprocessing import shared_memory

    def no_shm(*a, **kw):
        raise OSError(38, "Function not implemented")  # a sandbox without /dev/shm

    monkeypatch.setattr(shared_memory, "SharedMemory", no_shm)
    with caplog.at_level("WARNING", logger="courtside.hw_mocks.camera"):
        cam = MockCamera(WORLD(), name="a", realtime=False, world_factory=WORLD)
    assert cam.sensor_pid is None
    assert any(r.getMessage() == "mock_sensor_process_unavailable" for r in caplog.records)
    cam.open()
    cam.start()
    assert cam.read().data.shape == (180, 320)


def test_the_sensor_runs_above_the_host_where_it_may(pair):
    """A real sensor never waits for the host's CPU: the mock's process gets SENSOR_PRIORITY_STEPS
    nice levels above the fork server it came from, where the user may raise priorities."""
    from hw_mocks.render_process import SENSOR_PRIORITY_STEPS

    _, cam = pair
    cam.open()
    pid = cam.sensor_pid
    parent = int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[1])  # the fork server
    want = max(-20, os.getpriority(os.PRIO_PROCESS, parent) - SENSOR_PRIORITY_STEPS)
    if os.geteuid() != 0:
        pytest.skip("raising a process's priority needs root (or CAP_SYS_NICE)")
    assert os.getpriority(os.PRIO_PROCESS, pid) == want
