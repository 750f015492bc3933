"""The operator console's view of the appliance: appliance.console.ConsoleBackend on a Supervisor."""

from __future__ import annotations

from typing import Any


class SupervisorBackend:
    def __init__(self, supervisor: Any) -> None:
        self.sup = supervisor

    def status(self) -> dict[str, Any]:
        st = self.sup.status()
        cams = {}
        recording: dict[str, Any] = {}
        for c in st["cameras"]:
            cams[c["name"]] = {"fps": c["fps"], "drops": c["frames_dropped"], "exposure_us": c["exposure_us"],
                               "gain_db": c["gain_db"], "state": c["state"]}
            r = c.get("recorder") or {}
            if r:
                recording[c["name"]] = (f"segment {r.get('segment_path')}, queue {r.get('queue_depth')}/"
                                        f"{r.get('queue_capacity')}, disk free {(r.get('disk_free_bytes') or 0) / 1e9:.1f} GB")
        a = st["analysis"]
        recording["analysis"] = f"queue {a['queue']}/{a['queue_capacity']}, busy {a['busy'] or '-'}"
        box = st.get("button_box") or {}
        return {"armed": st["armed"], "cameras": cams, "recording": recording,
                "button_box": {k: v for k, v in box.items() if not isinstance(v, (dict, list))},
                "last_verdict": self._console_verdict(st.get("last_verdict"))}

    def arm(self) -> None:
        self.sup._set_armed(True)

    def disarm(self) -> None:
        self.sup._set_armed(False)

    def trigger(self) -> str:
        res = self.sup.trigger("console")
        return f"trigger #{res['id']} queued (position {res['position']})"

    def last_verdict(self) -> dict[str, Any] | None:
        return self._console_verdict(self.sup.last_verdict())

    def verdict(self, n: int) -> dict[str, Any] | None:
        return self._console_verdict(self.sup.verdict(int(n)))

    def set_control(self, camera: str, name: str, value: float) -> float:
        return float(self.sup.set_control(camera, name, float(value)))

    def recent_log(self, n: int) -> list[str]:
        return list(self.sup.recent.lines)[-int(n):]

    @staticmethod
    def _console_verdict(v: dict[str, Any] | None) -> dict[str, Any] | None:
        if not v or v.get("distance_to_line_mm") is None:
            return None if not v else {"n": v["id"], "call": str(v.get("verdict")), "distance_mm": float("nan"),
                                       "interval_mm": [float("nan"), float("nan")], "camera": v.get("camera")}
        call = "TOO_CLOSE" if v.get("verdict") == "TOO_CLOSE_TO_CALL" else str(v.get("verdict"))
        return {"n": v["id"], "call": call, "distance_mm": float(v["distance_to_line_mm"]),
                "interval_mm": list(v.get("ci95_mm") or [0.0, 0.0]), "camera": v.get("camera")}
