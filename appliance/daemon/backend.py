"""The operator console's view of the appliance: appliance.console.ConsoleBackend on a Supervisor."""

from __future__ import annotations

from typing import Any

BOX_KEYS = ("state", "port", "firmware", "triggers", "cancels", "reconnects", "heartbeat_age_s", "last_error")


def camera_state(c: dict[str, Any]) -> str:
    text = f"{c['state']}, {c['frames_delivered']} frames, {c['reopens']} reopens"
    if c.get("last_error") and c["state"] != "streaming":
        text += f", last error: {c['last_error']}"
    return text


def recorder_line(r: dict[str, Any]) -> str:
    dropped = (r.get("dropped_by_queue") or 0) + (r.get("dropped_disk_full") or 0)
    return (f"segment {r.get('segment_path')}, queue {r.get('queue_depth')}/{r.get('queue_capacity')}, "
            f"written {r.get('frames_written')}, dropped {dropped}, "
            f"disk free {(r.get('disk_free_bytes') or 0) / 1e9:.1f} GB" + (" DISK FULL" if r.get("disk_full") else ""))


def calibration_line(c: dict[str, Any]) -> str:
    """A camera's calibration as the analysis process last checked it (calibration_state)."""
    if c.get("state") == "none":
        return "none (its calls are not measured; courtside calibrate makes one)"
    if c.get("state") == "unusable":
        return f"UNUSABLE: {c.get('error')} ({c.get('hint')})"
    # the marks' RMS in px only: in mm it is ruled by the farthest marks, not by the line (whose own
    # check is the camera's `line:`)
    text = f"{c.get('path')}, RMS {c.get('rms_px')} px"
    return text + (f", made {c['created']}" if c.get("created") else "")


def line_check_text(c: dict[str, Any]) -> str:
    """A camera's last line check: where the painted line lies against its calibration."""
    where = f"in #{c['id']}" if c.get("id") is not None else f"at {c.get('seen', '?')}"  # a call's window, or between calls
    if c.get("error"):
        return f"not checked {where}: {c['error']}"
    if c.get("offset_mm") is None:
        return f"not seen well enough {where} ({c.get('edges', 0)} of {c.get('tried', 0)} edge places)"
    return f"{c['offset_mm']:+.1f} mm from its calibrated place {where} ({c.get('edges')} edges)"


def analysis_line(a: dict[str, Any]) -> str:
    state = "DOWN" if not a["alive"] else "alive" if a.get("ready", True) else "warming up (a call now waits for it)"
    return (f"pid {a['pid']} {state}, busy {a['busy'] or '-'}, "
            f"queue {a['queue']}/{a['queue_capacity']}, done {a['done']}, restarts {a['restarts']}"
            + (f", clips pending {a['clips_pending']}" if a.get("clips_pending") is not None else "")
            + (f", press to verdict median {lat['median']:.1f} s, slowest {lat['max']:.1f} s"
               if (lat := a.get("press_to_verdict_s")) else ""))


def outputs_line(o: dict[str, Any]) -> str:
    """The outputs directory (reports, clips, kept footage) against its limit (outputs.max_mb)."""
    mb = 1024 * 1024  # the unit of outputs.max_mb
    limit = f" of {o['max_bytes'] / mb:.0f} MB" if o.get("max_bytes") else " MB (no limit)"
    calls = int(o.get("calls") or 0)
    text = f"{o.get('bytes', 0) / mb:.0f}{limit}, {calls} call{'' if calls == 1 else 's'}"
    if o.get("calls_pruned_since_start"):
        text += f", {o['calls_pruned_since_start']} oldest calls pruned since start"
    if o.get("max_bytes") and o.get("bytes", 0) > o["max_bytes"]:
        text += " OVER LIMIT (nothing more may be deleted: see the log)"
    return text


def box_fields(box: dict[str, Any]) -> dict[str, Any]:
    """What both status views show of the button box."""
    out = {k: box[k] for k in BOX_KEYS if k in box and box[k] is not None}
    if isinstance(out.get("heartbeat_age_s"), float):
        out["heartbeat_age_s"] = round(out["heartbeat_age_s"], 1)
    return out or {"state": "not configured"}


def console_view(st: dict[str, Any]) -> dict[str, Any]:
    """The daemon's status document (Supervisor.status) in the shape the console's `status` lays
    out (appliance.console.format_status); `courtside status` lays out the same."""
    cams = {}
    for c in st["cameras"]:
        cams[c["name"]] = {"fps": c["fps"], "drops": c["frames_dropped"], "exposure_us": c["exposure_us"],
                           "gain_db": c["gain_db"], "state": camera_state(c),
                           "longest_read_gap_ms": c.get("longest_read_gap_ms")}
        if c.get("recorder"):
            cams[c["name"]]["recorder"] = recorder_line(c["recorder"])
        if c.get("calibration"):
            cams[c["name"]]["calibration"] = calibration_line(c["calibration"])
        if c.get("line_check"):
            cams[c["name"]]["line"] = line_check_text(c["line_check"])
    return {"summary": st["summary"], "armed": st["armed"], "cameras": cams, "analysis": analysis_line(st["analysis"]),
            **({"outputs": outputs_line(st["outputs"])} if st.get("outputs") else {}),
            "button_box": box_fields(st.get("button_box") or {}),
            "last_verdict": SupervisorBackend._console_verdict(st.get("last_verdict"))}


class SupervisorBackend:
    def __init__(self, supervisor: Any) -> None:
        self.sup = supervisor

    def status(self) -> dict[str, Any]:
        """The daemon's status in the console's shape: the same facts `courtside status` prints."""
        return console_view(self.sup.status())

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

    def recent_calls(self, n: int) -> list[str]:
        """The last n calls in events.jsonl (this run's and earlier ones), as `courtside calls` lists them."""
        from appliance.outputs.calls import call_line, latest_calls

        return [call_line(c) for c in latest_calls(self.sup.events.path, int(n))]

    def set_control(self, camera: str, name: str, value: float) -> float:
        return float(self.sup.set_control(camera, name, float(value)))

    def recent_log(self, n: int) -> list[str]:
        return list(self.sup.recent.lines)[-int(n):]

    @staticmethod
    def _console_verdict(v: dict[str, Any] | None) -> dict[str, Any] | None:
        if not v:
            return None
        if v.get("distance_to_line_mm") is None:  # NO_BOUNCE and the like: no distance to show
            return {"n": v["id"], "call": str(v.get("verdict") or v.get("state")), "camera": v.get("camera")}
        call = "TOO_CLOSE" if v.get("verdict") == "TOO_CLOSE_TO_CALL" else str(v.get("verdict"))
        by = v.get("called_by") or []
        return {"n": v["id"], "call": call, "distance_mm": float(v["distance_to_line_mm"]),
                "interval_mm": list(v.get("ci95_mm") or [0.0, 0.0]),
                "camera": "+".join(by) if len(by) > 1 else v.get("camera"),  # the cameras the call rests on
                "after_press_s": v.get("press_to_verdict_s")}
