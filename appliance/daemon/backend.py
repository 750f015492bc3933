"""The operator console's view of the appliance: the ConsoleBackend the console calls into."""

from __future__ import annotations

from typing import Any

from appliance.daemon.cli_status import format_status
from appliance.errors import UsageError
from appliance.units import parse_fps, parse_gain_db, parse_shutter_us

CONTROL_ALIASES = {"shutter": "exposure_us", "exposure": "exposure_us", "exposure_us": "exposure_us",
                   "gain": "gain_db", "gain_db": "gain_db", "fps": "frame_rate_hz", "frame_rate_hz": "frame_rate_hz"}


class SupervisorBackend:
    """Implements the console's backend protocol on top of a running Supervisor."""

    def __init__(self, supervisor: Any) -> None:
        self.sup = supervisor

    def status(self) -> str:
        return format_status(self.sup.status())

    def status_dict(self) -> dict[str, Any]:
        return self.sup.status()

    def arm(self) -> str:
        self.sup._set_armed(True)
        return "armed"

    def disarm(self) -> str:
        self.sup._set_armed(False)
        return "disarmed"

    def trigger(self) -> str:
        res = self.sup.trigger("console")
        return f"trigger #{res['id']} queued (position {res['position']})"

    def cancel(self) -> str:
        res = self.sup.cancel_last("console")
        return f"#{res['id']} cancelled"

    def last_verdict(self) -> str:
        v = self.sup.last_verdict()
        return "no verdict yet" if v is None else _verdict_text(v)

    def verdict(self, n: int) -> str:
        v = self.sup.verdict(int(n))
        if v is None:
            raise UsageError(f"no verdict #{n}", hint="`last` shows the newest")
        return _verdict_text(v)

    def set_control(self, camera: str, name: str, value: Any) -> str:
        key = CONTROL_ALIASES.get(name)
        if key is None:
            raise UsageError(f"unknown control {name!r}", hint="shutter, gain or fps")
        if isinstance(value, str):
            value = {"exposure_us": parse_shutter_us, "gain_db": parse_gain_db, "frame_rate_hz": parse_fps}[key](value)
        applied = self.sup.set_control(camera, key, float(value))
        unit = {"exposure_us": "us", "gain_db": "dB", "frame_rate_hz": "fps"}[key]
        return f"{camera} {name} = {applied:g} {unit}"

    def recent_log(self, n: int = 20) -> list[str]:
        return list(self.sup.recent.lines)[-int(n):]


def _verdict_text(v: dict[str, Any]) -> str:
    from appliance.daemon.supervisor import _verdict_line

    if v.get("state") in ("failed", "cancelled"):
        return f"#{v['id']} {v['state']}" + (f": {v['error']}" if v.get("error") else "")
    if v.get("state") in ("queued", "analysing"):
        return f"#{v['id']} {v['state']}"
    return _verdict_line(int(v["id"]), v)
