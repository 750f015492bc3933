"""The real V4L2 driver against the fake device at the ioctl boundary (hw_mocks/v4l2_device.py)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers import v4l2_ioctl as k
from drivers.base import CameraLost, CameraUnavailable, ControlOutOfRange, FrameTimeout
from drivers.v4l2 import V4L2Camera, list_devices, stable_names
from hw_mocks.v4l2_device import FakeFormat, FakeV4L2, FakeV4L2Device

BY_ID = "/dev/v4l/by-id/usb-Courtside_Fake_Camera_0001-video-index0"


class TimeSource:
    """Renders each frame as a flat image whose value encodes its mid-exposure time (ms mod 200)."""

    def __call__(self, t_ns: int, exposure_us: float, gain_db: float, height: int, width: int) -> np.ndarray:
        return np.full((height, width), self.value(t_ns), np.uint8)

    @staticmethod
    def value(t_ns: int) -> int:
        return int(round(t_ns / 1e6)) % 200 + 20


def small_device(**kw) -> FakeV4L2Device:
    kw.setdefault("formats", [FakeFormat("YUYV", "YUYV 4:2:2", [(640, 480), (320, 240)]), FakeFormat("GREY", "Grey", [(320, 240)])])
    kw.setdefault("frame_rates", (25.0, 50.0))
    return FakeV4L2Device("/dev/video0", aliases=(BY_ID,), **kw)


@pytest.fixture
def dev():
    d = small_device()
    with FakeV4L2(d):
        yield d


def test_exact_ioctl_sequence_open_format_controls_stream_stop(dev):
    cam = V4L2Camera("c0", BY_ID, width=320, height=240, pixel_format="YUYV", fps=50)
    cam.open()
    opened = dev.ioctl_names()
    assert opened == [
        "open", "QUERYCAP",
        "ENUM_FMT", "ENUM_FRAMESIZES", "ENUM_FRAMESIZES", "ENUM_FRAMESIZES",  # YUYV: 2 sizes, then EINVAL
        "ENUM_FMT", "ENUM_FRAMESIZES", "ENUM_FRAMESIZES",  # GREY: 1 size
        "ENUM_FMT",  # EINVAL ends the list
        "G_FMT", "S_FMT", "S_PARM", "G_PARM",
        "QUERYCTRL", "QUERYCTRL", "QUERYCTRL", "QUERYCTRL", "G_CTRL", "G_CTRL",
    ]
    assert dev.log[11][1] == {"fourcc": "YUYV", "width": 320, "height": 240}
    assert dev.log[12][1] == {"fps": 50.0}
    del dev.log[:]
    cam.controls.set("exposure_us", 2000)
    cam.controls.set("gain_db", 6.0)
    assert dev.log == [
        ("S_CTRL", {"id": hex(k.V4L2_CID_EXPOSURE_AUTO), "value": k.V4L2_EXPOSURE_MANUAL}),
        ("S_CTRL", {"id": hex(k.V4L2_CID_EXPOSURE_ABSOLUTE), "value": 20}),  # 2000 µs in 100 µs units
        ("G_CTRL", {"id": hex(k.V4L2_CID_EXPOSURE_ABSOLUTE)}),  # the driver's read-back
        ("G_CTRL", {"id": hex(k.V4L2_CID_EXPOSURE_ABSOLUTE)}),  # Controls.set's read-back
        ("S_CTRL", {"id": hex(k.V4L2_CID_GAIN), "value": 60}),
        ("G_CTRL", {"id": hex(k.V4L2_CID_GAIN)}),
        ("G_CTRL", {"id": hex(k.V4L2_CID_GAIN)}),
    ]
    del dev.log[:]
    cam.start()
    cam.read()
    cam.read()
    cam.stop()
    cam.close()
    assert dev.ioctl_names() == [
        "REQBUFS", "QUERYBUF", "QUERYBUF", "QUERYBUF", "QUERYBUF", "QBUF", "QBUF", "QBUF", "QBUF", "STREAMON",
        "DQBUF",  # first frame stays lent out (retain=1)
        "DQBUF", "QBUF",  # second frame: the first buffer goes back
        "STREAMOFF", "REQBUFS", "close",
    ]
    assert dev.log[0][1] == {"count": 4} and dev.log[-2][1] == {"count": 0}


def test_exposure_and_gain_read_back_with_rounding_and_per_frame_values(dev):
    with V4L2Camera("c0", "/dev/video0", width=320, height=240, fps=50) as cam:
        applied = cam.controls.set("exposure_us", 2049)
        assert applied == 2000.0
        assert cam.last_control_report.rounding == pytest.approx(-49.0)
        assert cam.controls.get("exposure_us") == 2000.0
        assert cam.controls.set("gain_db", 6.04) == pytest.approx(6.0)
        frames = [cam.read() for _ in range(4)]
        assert all(f.exposure_us == 2000.0 and f.gain_db == pytest.approx(6.0) for f in frames)
        # The camera applies a new exposure two frames later: frames say so, and match what it rendered.
        cam.controls.set("exposure_us", 1000)
        frames = [cam.read() for _ in range(4)]
        truth = dev.truth[-4:]
        assert [f.exposure_us for f in frames] == [t["exposure_us"] for t in truth] == [2000.0, 2000.0, 1000.0, 1000.0]
        assert [bool(f.meta.get("settling")) for f in frames] == [True, True, False, False]


def test_brightness_follows_exposure_and_gain():
    d = small_device()
    with FakeV4L2(d), V4L2Camera("c0", "/dev/video0", width=320, height=240, pixel_format="GREY") as cam:
        cam.controls.set("exposure_us", 1000)
        dark = float(cam.read().gray.mean())
        cam.stop()
        cam.controls.set("exposure_us", 2000)
        cam.controls.set("gain_db", 6.0)
        bright = float(cam.read().gray.mean())
    assert bright > 3 * dark


def test_out_of_range_exposure_names_the_range_and_never_reaches_the_device(dev):
    with V4L2Camera("c0", "/dev/video0", width=320, height=240) as cam:
        del dev.log[:]
        with pytest.raises(ControlOutOfRange) as err:
            cam.controls.set("exposure_us", 600_000)
        assert "100..500000 µs" in str(err.value)
        assert err.value.allowed.minimum == 100 and err.value.allowed.maximum == 500_000
        assert "S_CTRL" not in dev.ioctl_names()


def test_frames_carry_mid_exposure_timestamps_and_sequence():
    for tsrc in ("eof", "soe"):
        d = small_device(timestamp_source=tsrc, source=TimeSource())
        with FakeV4L2(d), V4L2Camera("c0", "/dev/video0", width=320, height=240, fps=25) as cam:
            cam.controls.set("exposure_us", 4000)
            frames = [cam.read() for _ in range(3)]
            for f, t in zip(frames, d.truth):
                assert f.seq == t["sequence"]
                assert abs(f.t_ns - t["t_mid_ns"]) < 1000  # the timeval has µs resolution
            assert frames[1].t_ns - frames[0].t_ns == pytest.approx(40e6, abs=1000)


def test_unplug_raises_camera_lost_and_reopen_after_replug_delivers_again(dev):
    cam = V4L2Camera("c0", BY_ID, width=320, height=240)
    cam.open()
    cam.start()
    for _ in range(3):
        cam.read()
    dev.unplug()
    with pytest.raises(CameraLost):
        cam.read()
    with pytest.raises(CameraUnavailable, match="no device"):
        cam.reopen()
    dev.replug()
    cam.reopen()
    frames = [cam.read() for _ in range(3)]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert cam.stats().frames_delivered == 6 and cam.stats().frames_dropped == 0
    cam.close()


def test_eio_while_streaming_is_camera_lost(dev):
    with V4L2Camera("c0", "/dev/video0", width=320, height=240) as cam:
        cam.read()
        dev.inject_eio()
        with pytest.raises(CameraLost, match="EIO"):
            cam.read()


def test_sequence_gaps_and_error_buffers_count_as_drops(dev):
    with V4L2Camera("c0", "/dev/video0", width=320, height=240) as cam:
        cam.read()
        dev.inject_gap(3)
        f = cam.read()
        assert f.seq == 4
        dev.inject_error_flag(1)
        g = cam.read()
        assert g.seq == 6  # seq 5 came back flagged ERROR and was given back
        s = cam.stats()
        assert s.frames_dropped == 4 and s.frames_delivered == 3 and s.errors == 1


def test_stall_times_out_and_the_camera_keeps_going(dev):
    with V4L2Camera("c0", "/dev/video0", width=320, height=240) as cam:
        cam.read()
        dev.inject_stall(0.15)
        with pytest.raises(FrameTimeout):
            cam.read(timeout_s=0.05)
        assert cam.read(timeout_s=1.0).seq == 1


def test_field_splitting_gives_two_half_height_frames_with_their_own_times():
    for tsrc in ("eof", "soe"):
        d = FakeV4L2Device(
            "/dev/video1", interlaced=True, source=TimeSource(), timestamp_source=tsrc,
            formats=[FakeFormat("UYVY", "UYVY 4:2:2", [(720, 576)])],
        )
        with FakeV4L2(d), V4L2Camera("sdi", "/dev/video1", width=720, height=576, field_split=True) as cam:
            assert cam.info().interlaced == "top_first"
            fields = [cam.read() for _ in range(6)]
        assert [f.field for f in fields] == ["top", "bottom"] * 3
        assert [f.seq for f in fields] == list(range(6))
        assert all(f.data.shape == (288, 1440) and f.height == 288 for f in fields)
        for i, f in enumerate(fields):
            t_true = d.truth[i // 2]["t_mid_ns"] + (i % 2) * 20_000_000  # 50 fields/s from 25 frames/s
            assert abs(f.t_ns - t_true) < 1000
            assert int(f.gray[0, 0]) == TimeSource.value(t_true)  # each field shows its own instant
        assert np.diff([f.t_ns for f in fields]) == pytest.approx([20e6] * 5, abs=1000)


def test_pixel_formats_give_the_luma_the_device_rendered():
    src = TimeSource()
    for fourcc in ("GREY", "YUYV", "UYVY", "NV12"):
        d = FakeV4L2Device("/dev/video0", source=src, formats=[FakeFormat(fourcc, fourcc, [(320, 240)])])
        with FakeV4L2(d), V4L2Camera("c0", "/dev/video0") as cam:
            f = cam.read()
            assert f.pixel_format == fourcc and f.gray.shape == (240, 320)
            assert np.all(f.gray == TimeSource.value(d.truth[0]["t_mid_ns"]))
            assert not f.data.flags.owndata  # a view of the mmap buffer, no copy


def test_mjpeg_used_only_when_nothing_else_is_offered():
    both = [FakeFormat("MJPG", "Motion-JPEG", [(320, 240)], compressed=True), FakeFormat("YUYV", "YUYV", [(320, 240)])]
    with FakeV4L2(FakeV4L2Device("/dev/video0", formats=both)), V4L2Camera("c0", "/dev/video0") as cam:
        assert cam.info().pixel_format == "YUYV"
    d = FakeV4L2Device("/dev/video0", source=TimeSource(), formats=both[:1])
    with FakeV4L2(d), V4L2Camera("c0", "/dev/video0") as cam:
        f = cam.read()
        assert f.pixel_format == "GREY" and f.data.shape == (240, 320)
        assert abs(float(f.data.mean()) - TimeSource.value(d.truth[0]["t_mid_ns"])) < 2


def test_unsupported_format_lists_what_the_device_offers(dev):
    with pytest.raises(CameraUnavailable) as err:
        V4L2Camera("c0", "/dev/video0", pixel_format="NV12").open()
    assert "YUYV, GREY" in str(err.value)
    with pytest.raises(CameraUnavailable) as err:
        V4L2Camera("c0", "/dev/video0", width=1920, height=1080, pixel_format="YUYV").open()
    assert "640x480, 320x240" in str(err.value)


def test_permission_denied_names_the_video_group():
    with FakeV4L2(small_device(access_denied=True)):
        with pytest.raises(CameraUnavailable) as err:
            V4L2Camera("c0", BY_ID).open()
    assert "'video' group" in err.value.hint


def test_second_opener_cannot_take_a_streaming_device(dev):
    with V4L2Camera("a", "/dev/video0", width=320, height=240) as a:
        a.read()
        with pytest.raises(CameraUnavailable, match="another program"):
            V4L2Camera("b", "/dev/video0", width=640, height=480).open()


def test_frame_rate_set_while_streaming_restarts_and_reads_back(dev):
    with V4L2Camera("c0", "/dev/video0", width=320, height=240, fps=50) as cam:
        cam.read()
        assert cam.controls.bounds("frame_rate_hz").minimum == 25.0
        assert cam.controls.set("frame_rate_hz", 25) == 25.0
        a, b = cam.read(), cam.read()
        assert b.t_ns - a.t_ns == pytest.approx(40e6, abs=1000)


def test_retained_buffer_stays_valid_until_the_next_read(dev):
    with V4L2Camera("c0", "/dev/video0", width=320, height=240) as cam:
        f1 = cam.read()
        idx_queued = [b.index for b in dev.buffers if b.state == "queued"]
        assert len(idx_queued) == 3  # the one behind f1 is lent out
        cam.read()
        assert len([b for b in dev.buffers if b.state == "queued"]) == 3
        assert f1.data.shape == (240, 320)


def test_listing_and_stable_names(dev):
    assert list_devices() == ["/dev/video0"]
    assert stable_names() == {"/dev/video0": BY_ID}


def test_poll_reports_frames_and_unplug(dev):
    import select

    with V4L2Camera("c0", "/dev/video0", width=320, height=240) as cam:
        cam.start()
        p = select.poll()
        p.register(cam._fd, select.POLLIN)
        assert p.poll(100) == [(cam._fd, select.POLLIN)]
        dev.unplug()
        assert p.poll(100) == [(cam._fd, select.POLLERR | select.POLLHUP)]


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(st.floats(min_value=100.0, max_value=500_000.0, allow_nan=False))
def test_exposure_rounds_to_the_nearest_100us_step_and_reports_it(exposure_us):
    with FakeV4L2(small_device()), V4L2Camera("c0", "/dev/video0", width=320, height=240) as cam:
        applied = cam.controls.set("exposure_us", exposure_us)
        assert applied % 100 == 0 and abs(applied - exposure_us) <= 50.0 + 1e-9
        assert 100 <= applied <= 500_000
        assert cam.last_control_report.rounding == pytest.approx(applied - exposure_us)


def test_copy_mode_frames_own_their_pixels_and_buffers_go_back_at_once():
    d = small_device(source=TimeSource(), interlaced=True, formats=[FakeFormat("UYVY", "UYVY", [(320, 240)])])
    with FakeV4L2(d), V4L2Camera("c0", "/dev/video0", field_split=True, copy=True) as cam:
        fields = [cam.read() for _ in range(4)]
        assert len([b for b in d.buffers if b.state == "queued"]) == 4  # none lent out
    assert all(f.data.flags.owndata and f.data.flags.c_contiguous for f in fields)
    # copies keep their content after the buffers were reused and unmapped
    for i, f in enumerate(fields):
        t_true = d.truth[i // 2]["t_mid_ns"] + (i % 2) * 20_000_000
        assert int(f.gray[0, 0]) == TimeSource.value(t_true)


def test_a_driver_that_grants_fewer_buffers_streams_and_says_how_long_capture_may_fall_behind(dev, caplog):
    # the fake driver caps REQBUFS at 32 (VIDEO_MAX_FRAME), as many real ones do
    cam = V4L2Camera("c0", BY_ID, width=320, height=240, pixel_format="YUYV", fps=50, buffers=64, copy=True)
    cam.open()
    del dev.log[:]
    with caplog.at_level("WARNING", logger="courtside.drivers.v4l2"):
        cam.start()
    assert dev.log[0] == ("REQBUFS", {"count": 64}) and len(dev.buffers) == 32
    assert cam.stats().extra["buffers"] == 32
    warned = [r for r in caplog.records if r.getMessage() == "v4l2_fewer_buffers"]
    assert len(warned) == 1
    assert (warned[0].requested, warned[0].granted, warned[0].stall_margin_ms) == (64, 32, 640)
    assert cam.read().data.shape[0] == 240  # and it streams
    cam.stop()
    cam.close()


def test_the_factory_gives_the_configured_buffer_count_to_the_v4l2_driver():
    from appliance.config import CameraConfig
    from drivers.factory import make_camera

    assert make_camera(CameraConfig(name="a", driver="v4l2", address="/dev/video0")).n_buffers == 32
    assert make_camera(CameraConfig(name="a", driver="v4l2", address="/dev/video0", buffers=8)).n_buffers == 8
