"""Host bridge against the virtual button box over a real pty opened by pyserial."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

import pytest

from firmware_bridge import protocol as P
from firmware_bridge.bridge import (STATE_CONNECTED, STATE_LOST, STATE_MISMATCH, ButtonBridge, ButtonBoxLost,
                                    ProtocolVersionMismatch, TriggerEvent, UnknownLedPattern)
from hw_mocks.button_box import Faults, VirtualButtonBox


class Collector:
    def __init__(self) -> None:
        self.triggers: list[TriggerEvent] = []
        self.cancels: list[TriggerEvent] = []
        self.arrived_ns: list[int] = []
        self.lock = threading.Lock()

    def on_trigger(self, ev: TriggerEvent) -> None:
        with self.lock:
            self.triggers.append(ev)
            self.arrived_ns.append(time.monotonic_ns())

    def on_cancel(self, ev: TriggerEvent) -> None:
        with self.lock:
            self.cancels.append(ev)


def wait_for(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.005) -> float:
    """Seconds until `cond()` held; fails the test after `timeout_s`."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(step_s)
    return time.monotonic() - t0


@pytest.fixture
def rig(tmp_path: Path):
    made: list = []

    def make(speed: float = 1.0, faults: Faults | None = None, version: int = P.PROTOCOL_VERSION,
             heartbeat_timeout_s: float = 3.0) -> tuple[VirtualButtonBox, ButtonBridge, Collector]:
        box = VirtualButtonBox(tmp_path, speed=speed, faults=faults, version=version, seed=7).start()
        got = Collector()
        bridge = ButtonBridge(box.path, got.on_trigger, got.on_cancel, heartbeat_timeout_s=heartbeat_timeout_s)
        made.extend([bridge, box])
        bridge.start()
        return box, bridge, got

    yield make
    for thing in made:
        thing.stop()


def test_press_becomes_one_trigger_with_the_press_time_not_the_arrival_time(rig) -> None:
    # Every TRIGGER's first two copies are lost: it arrives ≥ 200 ms after the press.
    box, bridge, got = rig(faults=Faults(drop_trigger_copies=2))
    st = bridge.wait_connected(2.0)
    assert st.firmware.startswith("courtside-box") and st.protocol_version == P.PROTOCOL_VERSION
    wait_for(lambda: bridge.status().clock_offset_ns is not None, 3.0)
    recs = [box.press(hold_ms=40) for _ in range(3)]
    wait_for(lambda: len(got.triggers) == 3 and box.idle(), 5.0)
    time.sleep(0.3)  # resends after the ACK would show up here as extra triggers
    assert [ev.t_box_ms for ev in got.triggers] == [r.sim_ms for r in recs]
    assert [ev.seq for ev in got.triggers] == [1, 2, 3]
    for ev, rec, arrived in zip(got.triggers, recs, got.arrived_ns):
        assert arrived - rec.scheduled_ns > 150e6  # the bytes really came late
        assert ev.source == "button" and not ev.long_press
        # ±15 ms on a shared 2-core machine; the arrival was ≥ 200 ms late.
        assert abs(ev.t_host_ns - rec.scheduled_ns) < 15e6, (ev.t_host_ns - rec.scheduled_ns) / 1e6
    assert bridge.status().triggers == 3 and bridge.status().resends == 0


def test_thousand_presses_through_five_percent_corruption_both_ways(rig) -> None:
    faults = Faults(to_host=0.05, to_box=0.05, noise=0.02, seed=5)
    box, bridge, got = rig(speed=10.0, faults=faults)
    bridge.wait_connected(3.0)
    recs = []
    for i in range(1000):
        long = i % 100 == 50
        recs.append(box.press(hold_ms=1600 if long else 25 + i % 20, chatter_ms=i % 11, gap_ms=30))
    wait_for(lambda: len(got.triggers) >= 1000 and len(got.cancels) >= 10 and box.idle(), 90.0, 0.05)
    time.sleep(0.3)
    assert len(got.triggers) == 1000 and len(got.cancels) == 10  # no phantoms, none lost
    # a resend overtakes nothing it should not: order may change, the set may not
    assert sorted(ev.t_box_ms for ev in got.triggers) == [r.sim_ms for r in recs]
    assert len({ev.seq for ev in got.triggers + got.cancels}) == 1010
    trigger_seq = {ev.t_box_ms: ev.seq for ev in got.triggers}
    for ev in got.cancels:
        assert ev.long_press and ev.press_seq == trigger_seq[ev.t_box_ms]
    st = bridge.status()
    assert faults.damaged_to_host > 40 and faults.damaged_to_box > 30  # the line really was bad (≈ 5 %)
    assert st.corrupt_frames > 0 and st.connected
    bridge.set_led("too_close")
    wait_for(lambda: box.sim.fw.led_pattern == "too_close", 2.0)  # healed even if the LED frame is hit


def test_unplug_then_replug_reconnects_within_a_second(rig) -> None:
    box, bridge, got = rig()
    bridge.wait_connected(2.0)
    bridge.set_led("armed")
    box.press(hold_ms=30)
    wait_for(lambda: len(got.triggers) == 1, 2.0)
    box.unplug()
    wait_for(lambda: bridge.status().state == STATE_LOST, 1.0)
    assert not bridge.status().connected and bridge.status().last_error
    time.sleep(0.6)
    box.replug()
    took = wait_for(lambda: bridge.status().connected, 2.0, 0.002)
    assert took < 1.0
    st = bridge.status()
    assert st.reconnects == 1 and st.port == box.path
    wait_for(lambda: box.sim.fw.led_pattern == "armed", 1.0)  # the LED comes back as it was
    box.press(hold_ms=30)  # the rebooted box counts from seq 1 again: not a resend
    wait_for(lambda: len(got.triggers) == 2, 2.0)
    assert got.triggers[1].seq == 1


def test_missing_heartbeats_mean_lost_then_found_again(rig) -> None:
    box, bridge, _ = rig(heartbeat_timeout_s=1.0)
    bridge.wait_connected(2.0)
    box.pause()
    age = bridge.status().heartbeat_age_s
    took = wait_for(lambda: bridge.status().state == STATE_LOST, 3.0)
    assert 1.0 - age - 0.05 < took < 2.5 and "heartbeat" in bridge.status().last_error
    box.resume()
    wait_for(lambda: bridge.status().connected, 2.0)


def test_protocol_version_mismatch_is_a_clear_error(rig) -> None:
    box, bridge, got = rig(version=2)
    with pytest.raises(ProtocolVersionMismatch) as err:
        bridge.wait_connected(2.0)
    assert "v2" in str(err.value) and f"v{P.PROTOCOL_VERSION}" in str(err.value) and err.value.hint
    box.press(hold_ms=30)
    time.sleep(0.3)
    assert bridge.status().state == STATE_MISMATCH and got.triggers == []


def test_box_appearing_after_start_is_found_and_bad_led_refused(tmp_path: Path) -> None:
    got = Collector()
    link = tmp_path / "usb-courtside_button_box-if00"
    bridge = ButtonBridge(str(link), got.on_trigger)
    bridge.start()
    try:
        with pytest.raises(ButtonBoxLost):
            bridge.wait_connected(0.3)
        assert "cannot open" in bridge.status().last_error
        with VirtualButtonBox(tmp_path) as box:
            assert box.path == str(link)
            assert bridge.wait_connected(1.0).state == STATE_CONNECTED
            with pytest.raises(UnknownLedPattern):
                bridge.set_led("disco")
    finally:
        bridge.stop()


def test_a_failing_callback_does_not_kill_the_bridge(rig) -> None:
    box, bridge, got = rig()
    calls: list[int] = []

    def explode(ev: TriggerEvent) -> None:
        calls.append(ev.seq)
        raise RuntimeError("daemon bug")

    bridge.on_trigger = explode
    bridge.wait_connected(2.0)
    box.press(hold_ms=30)
    box.press(hold_ms=30)
    wait_for(lambda: len(calls) == 2, 3.0)
    assert bridge.status().connected


def test_cli_button_against_the_virtual_box(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from firmware_bridge import cli_button

    parser = argparse.ArgumentParser()
    parser.add_argument("--config", default="/nonexistent")
    cli_button.add_arguments(parser)
    assert cli_button.run(parser.parse_args(["--sim", "--press", "2", "--led", "out"])) == 0
    out = capsys.readouterr().out
    assert "courtside-box" in out and out.count("TRIGGER seq=") == 2 and "triggers 2" in out


def test_bridge_from_config() -> None:
    from appliance.config import TriggerConfig

    bridge = ButtonBridge.from_config(TriggerConfig(port="/dev/null-box", heartbeat_timeout_s=5.0), lambda ev: None)
    assert bridge.port == "/dev/null-box" and bridge.heartbeat_timeout_ns == 5_000_000_000
