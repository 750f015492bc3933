"""An in-memory ConsoleBackend for the console tests (not part of the product)."""

from __future__ import annotations

from typing import Any

from appliance.errors import CourtsideError

LIMITS = {"exposure_us": (20.0, 33_000.0), "gain_db": (0.0, 24.0), "frame_rate_hz": (1.0, 60.0)}


class FakeConsoleBackend:
    def __init__(self, missing: tuple[str, ...] = ()) -> None:
        self.missing = set(missing)  # methods that raise NotImplementedError, like an early build
        self.armed = False
        self.triggers = 0
        self.status_calls = 0
        self.controls: dict[str, dict[str, float]] = {
            "left": {"exposure_us": 1000.0, "gain_db": 3.0, "frame_rate_hz": 50.0},
            "right": {"exposure_us": 500.0, "gain_db": 0.0, "frame_rate_hz": 50.0},
        }
        self.verdicts: list[dict[str, Any]] = [
            {"n": 1, "call": "IN", "distance_mm": -31.0, "interval_mm": [-36.0, -26.0], "camera": "left"},
            {"n": 2, "call": "OUT", "distance_mm": 12.0, "interval_mm": [8.0, 16.0], "camera": "left", "after_press_s": 2.34},
        ]
        self.log = [f"ts=… level=warning msg=warning_{i}" for i in range(30)]

    def _check(self, name: str) -> None:
        if name in self.missing:
            raise NotImplementedError(name)

    def status(self) -> dict[str, Any]:
        self._check("status")
        self.status_calls += 1
        return {
            "armed": self.armed,
            "cameras": {name: {"fps": c["frame_rate_hz"] - 0.1, "drops": 2, "exposure_us": c["exposure_us"],
                               "gain_db": c["gain_db"]} for name, c in self.controls.items()},
            "recording": {"state": "recording", "disk_free_gb": 41.5},
            "button_box": {"state": "connected", "firmware": "courtside-box 1.0.0"},
            "last_verdict": self.verdicts[-1] if self.verdicts else None,
        }

    def arm(self) -> None:
        self._check("arm")
        self.armed = True

    def disarm(self) -> None:
        self._check("disarm")
        self.armed = False

    def trigger(self) -> str:
        self._check("trigger")
        self.triggers += 1
        return f"measuring (trigger #{self.triggers})"

    def last_verdict(self) -> dict[str, Any] | None:
        self._check("last_verdict")
        return self.verdicts[-1] if self.verdicts else None

    def verdict(self, n: int) -> dict[str, Any] | None:
        self._check("verdict")
        return next((v for v in self.verdicts if v["n"] == n), None)

    def set_control(self, camera: str, name: str, value: float) -> float:
        self._check("set_control")
        if camera not in self.controls:
            raise CourtsideError(f"no camera named {camera!r}", hint="cameras: " + ", ".join(self.controls))
        lo, hi = LIMITS[name]
        applied = min(max(value, lo), hi)  # like a camera that clamps
        self.controls[camera][name] = applied
        return applied

    def recent_log(self, n: int) -> list[str]:
        self._check("recent_log")
        return self.log[-n:]

    def recent_calls(self, n: int) -> list[str]:
        self._check("recent_calls")
        return [f"#{v['n']} {v['call']} by {abs(v['distance_mm']):.0f} mm  [report, replay, footage]" for v in self.verdicts][-n:]
