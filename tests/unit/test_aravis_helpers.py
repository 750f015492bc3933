"""Pure parts of the Aravis driver: frame-id unwrapping, device clock mapping, the GVCP probe."""

from __future__ import annotations

import socket
import struct
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.aravis import DeviceClock, FrameIdUnwrapper
from drivers.base import CameraError
from drivers.gvcp import gvcp_alive
from hw_mocks.aravis_fake import FakeGvCamera, NetnsUnavailable, only_loopback_here


def test_unwrapper_crosses_the_16_bit_wrap_and_maps_late_ids_below():
    u = FrameIdUnwrapper()
    assert [u(r) for r in [65533, 65534, 65535, 1, 2]] == [0, 1, 2, 3, 4]
    assert u(65535) == 2  # a late buffer from before the wrap
    assert u(3) == 5  # and the newest is not moved by it
    assert u.peek(10) == 12


@settings(max_examples=60, deadline=None)
@given(start=st.integers(1, 0xFFFF), steps=st.lists(st.integers(1, 50), min_size=1, max_size=80))
def test_unwrapper_counts_every_step_of_a_16_bit_id(start: int, steps: list[int]):
    u = FrameIdUnwrapper()
    raw, expected = start, 0
    assert u(raw) == 0
    for step in steps:
        raw = (raw - 1 + step) % 0xFFFF + 1  # ids 1..65535, 0 skipped
        expected += step
        assert u(raw) == expected


def test_unwrapper_keeps_64_bit_ids_as_they_are():
    u = FrameIdUnwrapper()
    assert [u(r) for r in [1 << 40, (1 << 40) + 3, (1 << 40) + 2]] == [0, 3, 2]


def test_device_clock_follows_the_fastest_frame_and_allows_drift():
    clock = DeviceClock(drift_ppm=100.0)
    true_offset = 5_000_000_000
    latencies = [900_000, 300_000, 2_000_000, 300_000, 1_500_000]
    mapped = []
    for i, latency in enumerate(latencies):
        device_ns = 1_000_000_000 + i * 20_000_000
        mapped.append(clock.map(device_ns, device_ns + true_offset + latency) - device_ns - true_offset)
    # after the 300 µs frame every timestamp sits within drift allowance of the minimum latency
    assert mapped[0] == 900_000
    assert all(300_000 <= m <= 300_000 + 3 * 2_000 for m in mapped[1:])
    clock.map(10, 20)  # device clock went backwards (reboot): start over
    assert clock.offset_ns == 10


class _Responder:
    """A loopback UDP socket answering GVCP READREG like a camera (or wrongly, or not at all)."""

    def __init__(self, mode: str) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.mode = mode
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            data, peer = self.sock.recvfrom(64)
        except OSError:
            return
        key, _flags, cmd, _length, req_id, address = struct.unpack(">BBHHHI", data[:12])
        assert key == 0x42 and cmd == 0x0080 and address == 0
        if self.mode == "ok":
            self.sock.sendto(struct.pack(">HHHHI", 0, 0x0081, 4, req_id, 0x00020000), peer)
        elif self.mode == "error":
            self.sock.sendto(struct.pack(">HHHHI", 0x8006, 0x0081, 4, req_id, 0), peer)

    def close(self) -> None:
        self.sock.close()


@pytest.mark.parametrize("mode,alive", [("ok", True), ("error", False), ("silent", False)])
def test_gvcp_probe(mode: str, alive: bool):
    responder = _Responder(mode)
    try:
        assert gvcp_alive("127.0.0.1", timeout_s=0.1, tries=1, port=responder.port) is alive
    finally:
        responder.close()


def test_gvcp_probe_on_a_closed_port_fails_at_once():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    assert gvcp_alive("127.0.0.1", timeout_s=1.0, tries=3, port=port) is False
    assert time.monotonic() - t0 < 0.5  # ICMP port unreachable, not three timeouts


def test_fake_camera_refuses_to_start_on_the_host_network():
    if only_loopback_here():
        pytest.skip("this test runs in a namespace with only loopback")
    with pytest.raises(NetnsUnavailable) as info:
        FakeGvCamera().start()
    assert "unshare" in info.value.hint


def test_constructor_rejects_bad_arguments():
    from drivers.aravis import AravisCamera

    with pytest.raises(CameraError, match="trigger"):
        AravisCamera("127.0.0.1", trigger_mode="sometimes")
    with pytest.raises(CameraError, match="buffers"):
        AravisCamera("127.0.0.1", n_buffers=2)
    with pytest.raises(CameraError, match="heartbeat_timeout_ms"):
        AravisCamera("127.0.0.1", heartbeat_timeout_ms=-1)
    with pytest.raises(CameraError, match="heartbeat_timeout_ms"):
        AravisCamera("127.0.0.1", heartbeat_timeout_ms=500)  # shorter than Aravis's heartbeat can keep


def test_the_configured_heartbeat_timeout_reaches_the_driver():
    from appliance.config import CameraConfig
    from drivers.factory import make_camera

    cam = make_camera(CameraConfig(name="far", driver="aravis", address="192.168.50.10", heartbeat_timeout_ms=8000))
    assert cam.heartbeat_timeout_ms == 8000  # written to the camera on open (tests/hil/test_aravis.py)
    assert make_camera(CameraConfig(name="far", driver="aravis", address="192.168.50.10")).heartbeat_timeout_ms == 0


def test_the_buffer_pool_holds_the_configured_frames_and_outgrows_the_recorder_queue():
    from appliance.config import CameraConfig
    from appliance.daemon.watchdog import default_opener
    from drivers.factory import make_camera

    cfg = CameraConfig(name="far", driver="aravis", address="192.168.50.10")
    assert make_camera(cfg).n_buffers == 32  # the config's default
    assert make_camera(CameraConfig(name="far", driver="aravis", address="192.168.50.10", buffers=64)).n_buffers == 64
    # the recorder's queue holds frames that view pooled buffers: the pool must stay larger
    assert make_camera(cfg, frames_held=50).n_buffers == 54
    assert default_opener(cfg, frames_held=50).n_buffers == 54  # the daemon's way in
