"""The button box firmware under CPython: simulated pin and clock, in-memory UART, shared vectors."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from firmware_bridge import protocol as P
from firmware_bridge.firmware import app
from hw_mocks.button_box import TICKS_PERIOD, SimBox

VECTORS = {v["name"]: v for v in json.loads((Path(P.__file__).parent / "test_vectors.json").read_text())["vectors"]}
CORRUPT = json.loads((Path(P.__file__).parent / "test_vectors.json").read_text())["corrupt"]


def triggers(msgs: list[dict]) -> list[dict]:
    return [m for m in msgs if m["type"] == P.TRIGGER]


def test_boot_sends_hello_and_heartbeat_as_in_the_shared_vectors() -> None:
    box = SimBox(boot_id=0x12345678)
    box.run_ms(1)
    assert box.uart.frames[0].hex() == VECTORS["hello_box"]["hex"]
    box.run_ms(1000)
    assert box.uart.frames[-1].hex() == VECTORS["heartbeat_box"]["hex"]


def test_hello_request_is_answered_with_hello() -> None:
    box = SimBox(boot_id=0x12345678)
    box.run_ms(5)
    box.uart.frames.clear()
    box.uart.rx.extend(bytes.fromhex(VECTORS["hello_request"]["hex"]))
    box.run_ms(2)
    assert [f.hex() for f in box.uart.frames] == [VECTORS["hello_box"]["hex"]]


@pytest.mark.parametrize("chatter_ms", range(1, 16))
def test_chatter_is_one_press_reported_at_the_first_edge(chatter_ms: int) -> None:
    box = SimBox()
    rng = random.Random(chatter_ms)
    starts = [box.button.press(100 + i * 400, hold_ms=rng.randint(40, 200), chatter_ms=chatter_ms, rng=rng)
              for i in range(5)]
    box.run_ms(box.button.end_ms + 100)
    sent = triggers(box.uart.take_messages())
    firsts = {}
    for m in sent:  # unacknowledged triggers are resent with the same seq
        firsts.setdefault(m["seq"], m)
    assert [m["t_ms"] for m in firsts.values()] == starts
    assert [m["seq"] for m in firsts.values()] == [1, 2, 3, 4, 5]
    assert all(m["flags"] == 0 for m in sent)
    assert box.fw.presses == 5


@pytest.mark.parametrize("width_ms", [1, 2])
def test_a_spike_on_the_cable_is_not_a_press(width_ms: int) -> None:
    box = SimBox()
    for i in range(5):
        box.button.glitch(100 + i * 100, width_ms)
    real = box.button.press(700, hold_ms=60, chatter_ms=8, rng=random.Random(3))
    box.button.glitch(900, width_ms)
    box.run_ms(box.button.end_ms + 100)
    firsts = {m["seq"]: m for m in reversed(triggers(box.uart.take_messages()))}
    assert [m["t_ms"] for m in firsts.values()] == [real]
    assert box.fw.presses == 1 and box.fw.glitches == 6


def test_a_press_is_reported_a_few_ms_after_its_first_edge() -> None:
    box = SimBox()
    box.button.press(100, hold_ms=60)
    box.run_ms(100 + app.CONFIRM_MS - 2)
    assert triggers(box.uart.take_messages()) == []
    box.run_ms(2)
    (m,) = triggers(box.uart.take_messages())
    assert m["t_ms"] == 100


def test_long_press_sends_cancel_with_the_press_it_belongs_to() -> None:
    box = SimBox()
    box.button.press(50, hold_ms=app.LONG_PRESS_MS + 100, chatter_ms=6)
    box.button.press(app.LONG_PRESS_MS + 400, hold_ms=app.LONG_PRESS_MS - 200)
    box.run_ms(box.button.end_ms + 50)
    uniq = {m["seq"]: m for m in triggers(box.uart.take_messages())}
    assert sorted(uniq) == [1, 2, 3]
    assert uniq[1]["flags"] == 0 and uniq[1]["t_ms"] == 50
    assert uniq[2] == {"type": P.TRIGGER, "seq": 2, "t_ms": 50, "flags": P.FLAG_LONG_PRESS, "press_seq": 1}
    assert uniq[3]["flags"] == 0  # 1.3 s is not long
    assert box.fw.long_presses == 1


@pytest.mark.parametrize("start_ms", [0, TICKS_PERIOD - 2500])
def test_heartbeat_every_second_across_ticks_wrap(start_ms: int) -> None:
    box = SimBox(start_ms=start_ms)
    box.run_ms(10_001)
    beats = [m for m in box.uart.take_messages() if m["type"] == P.HEARTBEAT]
    assert [b["t_ms"] for b in beats] == list(range(0, 10_001, 1000))


def test_unacknowledged_trigger_is_resent_until_acked() -> None:
    box = SimBox()
    box.send({"type": P.HEARTBEAT, "t_ms": 0})  # the host is talking: fast resend
    box.button.press(20, hold_ms=50)
    box.run_ms(20 + 5 * app.RESEND_MS + 10)
    first = [f for f in box.uart.frames if P.Decoder().feed(f)[0]["type"] == P.TRIGGER]
    assert len(first) == 6 and len(set(first)) == 1  # the same bytes: same seq, same t_ms
    box.uart.frames.clear()
    box.uart.rx.extend(bytes.fromhex(VECTORS["ack_first"]["hex"]))
    box.run_ms(3 * app.RESEND_MS)
    assert triggers(box.uart.take_messages()) == []
    assert box.fw.pending == []


def test_resend_slows_down_while_the_host_is_silent() -> None:
    box = SimBox()
    box.button.press(20, hold_ms=50)
    box.run_ms(3020)
    assert len(triggers(box.uart.take_messages())) == 3  # at 20, 1020 and 2020 ms

def test_queue_overflow_drops_oldest_and_reports() -> None:
    box = SimBox()
    for i in range(app.MAX_PENDING + 1):
        box.button.press(20 + i * 100, hold_ms=40)
    box.run_ms(box.button.end_ms + 50)
    msgs = box.uart.take_messages()
    assert {"type": P.ERROR, "code": P.E_QUEUE_FULL} in msgs
    assert [item[0] for item in box.fw.pending] == list(range(2, app.MAX_PENDING + 2))


@pytest.mark.parametrize("pattern", P.LED_PATTERNS)
def test_led_command_shows_its_pattern(pattern: str) -> None:
    box = SimBox()
    box.run_ms(10)
    box.uart.rx.extend(bytes.fromhex(VECTORS[f"led_{pattern}"]["hex"]))
    box.run_ms(1)
    assert box.fw.led_pattern == pattern
    red, green, blue, on_ms, period = app.LED_TABLE[pattern]
    seen = set()
    for _ in range(40):  # sample 2 s of the pattern at 50 ms
        box.run_ms(50)
        seen.add(box.rgb())
    lit = (red, green, blue)
    assert seen == ({lit} if not period else {lit, (0, 0, 0)})
    beats = [m for m in box.uart.take_messages() if m["type"] == P.HEARTBEAT]
    assert beats[-1]["led"] == P.LED_PATTERNS.index(pattern)


def test_press_flashes_white_and_chirps_then_unknown_led_is_refused() -> None:
    box = SimBox()
    box.send({"type": P.LED, "pattern": 1})
    box.button.press(30, hold_ms=60)
    box.run_ms(30 + app.CONFIRM_MS)  # the press is confirmed CONFIRM_MS - 1 ms after its edge
    assert box.rgb() == (1, 1, 1) and box.buzzer.level == 1
    box.run_ms(app.FLASH_MS)
    assert box.rgb() == (0, 1, 0) and box.buzzer.level == 0
    box.send({"type": P.LED, "pattern": 99})
    box.run_ms(2)
    assert {"type": P.ERROR, "code": P.E_UNKNOWN_LED} in box.uart.take_messages()
    assert box.fw.led_pattern == "armed"


def test_silent_host_shows_no_host_blink() -> None:
    box = SimBox()
    box.send({"type": P.LED, "pattern": 1})
    box.run_ms(app.HOST_SILENT_MS + 1050)
    assert box.fw.led_state(app.HOST_SILENT_MS - 1000) == (0, 1, 0)  # armed while the host talked
    assert box.fw.led_state(app.HOST_SILENT_MS + 1000) == app.NO_HOST[:3]


def test_corrupt_frames_are_counted_and_ignored() -> None:
    box = SimBox()
    for vec in CORRUPT:
        box.uart.rx.extend(bytes.fromhex(vec["hex"]))
    box.uart.rx.extend(bytes.fromhex(VECTORS["led_out"]["hex"]))
    box.run_ms(1001)
    beats = [m for m in box.uart.take_messages() if m["type"] == P.HEARTBEAT]
    assert beats[-1]["rx_corrupt"] == len([v for v in CORRUPT if v["reason"] != "foreign"])
    assert box.fw.led_pattern == "out"
