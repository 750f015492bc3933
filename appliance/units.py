"""Parsing of the units operators type: shutter `1/500`, `2000us`, `2ms`; gain `6dB`; fps `50`."""

from __future__ import annotations

import re

from appliance.errors import UsageError

_NUM = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"


def parse_shutter_us(text: str) -> float:
    """`1/500` (seconds as a fraction), `2000us`, `2000µs`, `2ms`, `0.002s` → microseconds."""
    t = text.strip().lower().replace("µ", "u").replace(" ", "")
    m = re.fullmatch(r"1/" + _NUM + r"s?", t)
    if m:
        denom = float(m.group(1))
        if denom > 0:
            return 1e6 / denom
    m = re.fullmatch(_NUM + r"(us|ms|s)?", t)
    if m:
        value = float(m.group(1))
        unit = m.group(2) or "us"
        value *= {"us": 1.0, "ms": 1e3, "s": 1e6}[unit]
        if value > 0:
            return value
    raise UsageError(
        f"cannot read shutter {text!r}", hint="write it as 1/500, 2000us, 2ms or 0.002s"
    )


def parse_gain_db(text: str) -> float:
    """`6`, `6dB`, `6 db` → 6.0 dB."""
    t = text.strip().lower().replace(" ", "")
    m = re.fullmatch(r"([-+]?[0-9]*\.?[0-9]+)(db)?", t)
    if not m:
        raise UsageError(f"cannot read gain {text!r}", hint="write it in decibels, e.g. 6 or 6dB")
    return float(m.group(1))


def parse_fps(text: str) -> float:
    t = text.strip().lower().replace(" ", "").removesuffix("fps").removesuffix("hz")
    try:
        value = float(t)
    except ValueError:
        value = -1.0
    if value <= 0:
        raise UsageError(f"cannot read frame rate {text!r}", hint="write frames per second, e.g. 50")
    return value


def parse_duration_s(text: str) -> float:
    """`3s`, `500ms`, `2.5` → seconds."""
    t = text.strip().lower().replace(" ", "")
    m = re.fullmatch(_NUM + r"(ms|s|min)?", t)
    if not m:
        raise UsageError(f"cannot read duration {text!r}", hint="write it as 3s, 500ms or 1min")
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "min": 60.0}[m.group(2) or "s"]


def format_shutter(exposure_us: float) -> str:
    """2000 → `1/500 s (2000 µs)`."""
    if exposure_us <= 0:
        return f"{exposure_us:g} µs"
    return f"1/{1e6 / exposure_us:.0f} s ({exposure_us:.0f} µs)"
