"""Wire protocol: shared vectors, round trips, and garbage that must never raise nor invent a TRIGGER."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge import protocol as p

VECTORS = json.loads((Path(p.__file__).parent / "test_vectors.json").read_text())


def test_crc_check_value_in_both_implementations(monkeypatch: pytest.MonkeyPatch) -> None:
    assert p.crc16(b"123456789") == 0x29B1
    monkeypatch.setattr(p, "_crc_hqx", None)  # the MicroPython path
    assert p.crc16(b"123456789") == 0x29B1
    rng = random.Random(1)
    for _ in range(50):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(40)))
        monkeypatch.setattr(p, "_crc_hqx", None)
        slow = p.crc16(data)
        monkeypatch.undo()
        assert p.crc16(data) == slow


@pytest.mark.parametrize("vec", VECTORS["vectors"], ids=lambda v: v["name"])
def test_shared_vector_encodes_and_decodes(vec: dict) -> None:
    msg = vec["message"]
    wire = bytes.fromhex(vec["hex"])
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    version = msg["proto"] if msg["type"] == p.HELLO else p.PROTOCOL_VERSION
    assert p.encode(msg, version=version).hex() == vec["hex"]
    dec = p.Decoder()
    assert dec.feed(wire) == [msg]
    assert dec.corrupt == 0


@pytest.mark.parametrize("vec", VECTORS["corrupt"], ids=lambda v: v["name"])
def test_corrupt_vector_is_counted_dropped_and_decoder_resyncs(vec: dict) -> None:
    good = bytes.fromhex(VECTORS["vectors"][0]["hex"])
    dec = p.Decoder()
    out = dec.feed(bytes.fromhex(vec["hex"]) + good)
    assert out == [VECTORS["vectors"][0]["message"]]
    if vec["reason"] == "foreign":
        assert dec.foreign == 1 and dec.corrupt == 0
    else:
        assert dec.counts[vec["reason"]] == 1 and dec.corrupt == 1


def test_stream_split_at_every_byte_boundary() -> None:
    wire = b"".join(bytes.fromhex(v["hex"]) for v in VECTORS["vectors"])
    expected = [v["message"] for v in VECTORS["vectors"]]
    for cut in range(1, len(wire)):
        dec = p.Decoder()
        assert dec.feed(wire[:cut]) + dec.feed(wire[cut:]) == expected


u32 = st.integers(0, 0xFFFFFFFF)
MESSAGES = st.one_of(
    st.builds(lambda b, fw: {"type": p.HELLO, "proto": p.PROTOCOL_VERSION, "boot_id": b, "fw": fw},
              u32, st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=32)),
    st.builds(lambda t, c, n, led: {"type": p.HEARTBEAT, "t_ms": t, "rx_corrupt": c, "pending": n, "led": led},
              u32, st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 255)),
    st.builds(lambda s, t, f, ps: {"type": p.TRIGGER, "seq": s, "t_ms": t, "flags": f, "press_seq": ps},
              u32, u32, st.integers(0, 1), u32),
    st.builds(lambda i: {"type": p.LED, "pattern": i}, st.integers(0, len(p.LED_PATTERNS) - 1)),
    st.builds(lambda s: {"type": p.ACK, "seq": s}, u32),
    st.builds(lambda c: {"type": p.ERROR, "code": c}, st.integers(0, 255)),
)


@given(st.lists(MESSAGES, min_size=1, max_size=8))
def test_round_trip_of_every_message(msgs: list[dict]) -> None:
    wire = b"".join(p.encode(m) for m in msgs)
    assert p.Decoder().feed(wire) == msgs


@given(st.binary(max_size=2000), st.integers(1, 64))
def test_garbage_never_raises_nor_yields_a_trigger(garbage: bytes, chunk: int) -> None:
    dec = p.Decoder()
    out = []
    for i in range(0, len(garbage), chunk):
        out += dec.feed(garbage[i : i + chunk])
    assert not [m for m in out if m["type"] == p.TRIGGER]


@settings(max_examples=200)
@given(
    st.lists(st.tuples(u32, u32, st.integers(0, 1)), min_size=1, max_size=6),
    st.lists(st.tuples(st.integers(0, 10_000), st.sampled_from(["flip", "drop", "insert", "zero"]), st.integers(0, 255)),
             max_size=12),
    st.binary(max_size=64),
)
def test_mangled_stream_yields_only_triggers_that_were_sent(triggers: list, edits: list, noise: bytes) -> None:
    sent = [{"type": p.TRIGGER, "seq": s, "t_ms": t, "flags": f, "press_seq": 0} for s, t, f in triggers]
    wire = bytearray(noise + b"".join(p.encode(m) + noise[:3] for m in sent))
    for pos, kind, value in edits:
        i = pos % len(wire)
        if kind == "flip":
            wire[i] ^= 1 << (value % 8)
        elif kind == "drop":
            del wire[i]
        elif kind == "insert":
            wire.insert(i, value)
        else:
            wire[i] = 0
        if not wire:
            break
    out = p.Decoder().feed(bytes(wire))
    for msg in out:
        if msg["type"] == p.TRIGGER:
            assert msg in sent


def test_oversize_frame_is_dropped_then_next_frame_decodes() -> None:
    good = p.encode({"type": p.ACK, "seq": 9})
    dec = p.Decoder()
    assert dec.feed(b"\x07" * 5000) == []
    assert dec.feed(b"\x00" + good) == [{"type": p.ACK, "seq": 9}]
    assert dec.counts["oversize"] == 1


def test_hello_of_another_version_is_readable_for_a_clear_error() -> None:
    wire = p.encode({"type": p.HELLO, "proto": 9, "boot_id": 1, "fw": "x"}, version=9)
    assert p.Decoder().feed(wire)[0]["proto"] == 9
