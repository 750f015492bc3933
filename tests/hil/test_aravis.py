"""AravisCamera against Debian's real `arv-fake-gv-camera-0.8`, inside a private network namespace.

All scenarios run once, in one child process started with `unshare -n` (Aravis discovery
broadcasts on every interface: it must never see the host network), and report JSON; the tests
below assert on that report. Without permission for `unshare -n` they skip, never fall back.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hw_mocks.aravis_fake import netns_unavailable_reason, run_in_private_netns

pytestmark = pytest.mark.aravis

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = Path(__file__).with_name("aravis_scenarios.py")


@pytest.fixture(scope="module")
def report() -> dict[str, Any]:
    reason = netns_unavailable_reason()
    if reason:
        pytest.skip(f"Aravis HIL needs a private network namespace: {reason}")
    pytest.importorskip("gi")
    proc = run_in_private_netns([sys.executable, str(SCENARIOS), "all"], timeout_s=150, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout)


def _scenario(report: dict[str, Any], name: str) -> dict[str, Any]:
    result = report[name]
    assert "exception" not in result, result.get("exception")
    return result


def test_controls_set_and_read_back(report: dict[str, Any]) -> None:
    r = _scenario(report, "controls")
    assert r["initial"] == {"exposure_us": 2000.0, "gain_db": 4.0, "frame_rate_hz": 50.0}
    assert r["set"] == {"exposure_us": 2000.0, "gain_db": 6.0, "frame_rate_hz": 50.0}
    assert r["readback"] == r["set"]
    # The fake's GainRaw is an integer 0..10 with no unit: reported as raw, not dB.
    assert r["gain_bounds"] == [0.0, 10.0, 1.0, "raw"]
    assert r["exposure_bounds"] == [10.0, 1e7, "µs"]
    assert r["out_of_range"] == {"hint": "allowed 10..1e+07 µs", "min": 10.0, "max": 1e7}
    assert r["info"] == {"model": "Aravis Fake", "width": 320, "height": 240, "pixel_format": "Mono8",
                         "packet_size": 1500, "heartbeat_timeout_ms": 10_000}  # set on open, read back
    assert r["own_heartbeat_timeout_ms"] == 3000  # 0 keeps the fake's own


def test_control_from_another_thread_runs_on_capture_thread(report: dict[str, Any]) -> None:
    t = _scenario(report, "controls")["threaded_set"]
    assert t["before"] == 2000.0
    assert t["returned"] == 3000.0 and t["device"] == 3000.0
    assert t["last_frame"] == 3000.0  # frames carry the exposure that applied


def test_acquire_without_loss(report: dict[str, Any]) -> None:
    r = _scenario(report, "acquire")
    n = len(r["seqs"])
    assert n == 120 and r["delivered"] == 120 and r["dropped"] == 0
    assert r["seqs"] == list(range(r["seqs"][0], r["seqs"][0] + n))
    assert r["shapes"] == [[240, 320]]
    extra = r["extra"]
    assert extra["n_failures"] == 0 and extra["n_missing_packets"] == 0 and extra["buffer_status"] == {}
    assert extra["n_completed_buffers"] >= 90  # copied from arv_stream every 0.5 s
    t = np.asarray(r["t_ns"], dtype=np.int64)
    dt = np.diff(t)
    assert (dt > 0).all()
    # 50 fps on the device clock; the fake's own scheduling jitters on a busy machine.
    assert abs(np.median(dt) - 20e6) < 1.5e6
    # the fake falls behind when the machine is loaded, never ahead
    assert 19e6 < (t[-1] - t[0]) / (n - 1) < 30e6
    # t_ns is CLOCK_MONOTONIC mid-exposure: never far from when the frame was read.
    lag_ms = np.asarray(r["lag_ns"]) / 1e6
    assert lag_ms.min() > -1.5 and np.median(lag_ms) < 30
    assert r["held_intact"] and r["later_changed"]
    assert r["again"] == list(range(r["again"][0], r["again"][0] + 5))


def test_lost_packets_are_counted_and_acquisition_goes_on(report: dict[str, Any]) -> None:
    for name in ("lossy", "lossy_resend"):
        r = _scenario(report, name)
        assert not r["timeouts"], r["timeouts"]
        assert r["delivered"] >= 10, name
        bad = sum(r["extra"]["buffer_status"].values())
        assert bad >= 10, name
        # every frame the camera sent is either delivered or counted as dropped
        assert r["delivered"] + r["dropped"] == r["last_seq"] + 1, name
        assert r["dropped"] >= 10, name
        assert r["extra"]["n_failures"] == bad, name  # our count matches arv_stream's
        seqs = r["seqs"]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    lossy_status = set(_scenario(report, "lossy")["extra"]["buffer_status"])
    assert "missing-packets" in lossy_status and lossy_status <= {"missing-packets", "timeout"}
    # with resend on, the fake ignores the requests and the buffers time out instead
    assert set(_scenario(report, "lossy_resend")["extra"]["buffer_status"]) == {"timeout"}


def test_killed_camera_is_lost_fast_and_picked_up_again(report: dict[str, Any]) -> None:
    r = _scenario(report, "lost_and_back")
    assert r["before"] == list(range(10))
    assert r["lost_after_s"] is not None and r["lost_after_s"] < 2.0
    assert "lost" in r["lost_message"] and "reconnect" in r["lost_message"]
    assert r["still_lost"]
    assert r["close_after_lost_s"] < 0.5
    assert r["reconnect_while_dead"] == "CameraUnavailable" and r["reconnect_while_dead_s"] < 2.0
    assert r["reconnect_s"] < 5.0
    assert r["after"] == list(range(20))  # new session, sequence restarts
    assert (np.diff(r["after_t_ns"]) > 0).all()
    assert r["stats_after"]["errors"] == 1


def test_software_trigger_gives_one_frame_per_trigger(report: dict[str, Any]) -> None:
    r = _scenario(report, "software_trigger")
    assert r["untriggered"] == "timeout" and r["after"] == "timeout"
    assert r["seqs"] == [0, 1, 2]
    assert r["extra_trigger_mode"] == "software"
