from __future__ import annotations

import pytest

from appliance.errors import UsageError
from appliance.units import format_shutter, parse_duration_s, parse_fps, parse_gain_db, parse_shutter_us


@pytest.mark.parametrize(
    "text,expected",
    [("1/500", 2000.0), ("1/1000s", 1000.0), ("2000us", 2000.0), ("2000µs", 2000.0), ("2ms", 2000.0),
     ("0.002s", 2000.0), ("2000", 2000.0), (" 1/250 ", 4000.0)],
)
def test_shutter(text: str, expected: float) -> None:
    assert parse_shutter_us(text) == pytest.approx(expected)


@pytest.mark.parametrize("text", ["", "fast", "1/0", "-2ms", "0", "2 minutes"])
def test_bad_shutter_says_how(text: str) -> None:
    with pytest.raises(UsageError) as info:
        parse_shutter_us(text)
    assert "1/500" in (info.value.hint or "")


def test_gain_fps_duration() -> None:
    assert parse_gain_db("6dB") == 6.0
    assert parse_gain_db("6") == 6.0
    assert parse_fps("50") == 50.0
    assert parse_fps("59.94fps") == pytest.approx(59.94)
    assert parse_duration_s("3s") == 3.0
    assert parse_duration_s("500ms") == 0.5
    with pytest.raises(UsageError):
        parse_gain_db("loud")
    with pytest.raises(UsageError):
        parse_fps("0")


def test_format_shutter() -> None:
    assert format_shutter(2000) == "1/500 s (2000 µs)"
