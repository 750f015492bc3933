"""`courtside status`'s human text from the daemon's status document."""

from __future__ import annotations

from typing import Any

from appliance.daemon.cli_status import format_status


def _status(dropped: int, gap_ms: float | None) -> dict[str, Any]:
    cam = {"name": "a", "state": "streaming", "frames_delivered": 5000, "reopens": 0, "last_error": "", "fps": 50.0,
           "frames_dropped": dropped, "exposure_us": 2000.0, "gain_db": 6.0, "longest_read_gap_ms": gap_ms,
           "recorder": None}
    return {"summary": "1/1 cameras streaming; queue 0", "pid": 42, "uptime_s": 100.0, "armed": True,
            "cameras": [cam], "button_box": {"state": "connected"},
            "analysis": {"pid": 43, "alive": True, "busy": None, "queue": 0, "queue_capacity": 16, "done": 0,
                         "restarts": 0, "clips_pending": 0},
            "last_verdict": None}


def test_a_camera_that_dropped_frames_shows_how_far_capture_fell_behind() -> None:
    text = format_status(_status(3, 912.4))
    assert "camera a [streaming, 5000 frames, 0 reopens]: 50.0 fps, 3 dropped (longest wait between frames 912 ms), " \
           "shutter 1/500 s" in text


def test_without_drops_the_camera_line_stays_short() -> None:
    text = format_status(_status(0, 41.0))
    assert "50.0 fps, 0 dropped, shutter" in text and "longest wait" not in text
    assert "0 dropped, shutter" in format_status(_status(0, None))


def test_the_console_shows_the_same_wait_beside_the_drops() -> None:
    from appliance.console import format_status as console_status

    st = {"armed": True, "cameras": {"a": {"fps": 50.0, "drops": 3, "exposure_us": 2000.0, "gain_db": 6.0,
                                           "state": "streaming", "longest_read_gap_ms": 912.4}}}
    assert any("3 dropped (longest wait between frames 912 ms), shutter 1/500 s" in line for line in console_status(st))
    st["cameras"]["a"].update(drops=0)
    assert any("0 dropped, shutter" in line for line in console_status(st))


def test_the_console_lays_status_out_as_courtside_status_a_line_per_part() -> None:
    from appliance.console import format_status as console_status

    st = {"summary": "NOT RECORDING (a: disk full); 2/2 cameras streaming; queue 0", "armed": True,
          "cameras": {n: {"fps": 50.0, "drops": 0, "exposure_us": 2000.0, "gain_db": 6.0, "state": "streaming",
                          "recorder": f"segment /rec/{n}.ts, queue 0/50, written 10, dropped 0"} for n in ("a", "b")},
          "analysis": "pid 7 alive, busy -, queue 0/16, done 1, restarts 0", "outputs": "812 of 51200 MB, 17 calls",
          "button_box": {"state": "connected"}, "last_verdict": None}
    lines = console_status(st)
    assert lines[0] == st["summary"]  # the daemon's own one-line state comes first, as in courtside status
    a = next(i for i, line in enumerate(lines) if line.startswith("camera a "))
    assert lines[a + 1] == "  recorder: segment /rec/a.ts, queue 0/50, written 10, dropped 0"  # under its camera
    assert "analysis: pid 7 alive, busy -, queue 0/16, done 1, restarts 0" in lines
    assert lines[lines.index("analysis: pid 7 alive, busy -, queue 0/16, done 1, restarts 0") + 1] == "outputs: 812 of 51200 MB, 17 calls"
    assert lines.index("button box: state=connected") < lines.index("analysis: pid 7 alive, busy -, queue 0/16, done 1, restarts 0")
    assert lines[-1] == "last verdict: none yet"
    assert not any(line.startswith("recording:") for line in lines)


def test_the_outputs_line_says_the_directory_against_its_limit_and_when_nothing_more_may_go() -> None:
    from appliance.daemon.backend import outputs_line

    mb = 1024 * 1024
    assert outputs_line({"bytes": 812 * mb, "max_bytes": 51200 * mb, "calls": 17}) == "812 of 51200 MB, 17 calls"
    assert outputs_line({"bytes": 812 * mb, "max_bytes": 0, "calls": 17}) == "812 MB (no limit), 17 calls"
    over = outputs_line({"bytes": 3 * mb, "max_bytes": 2 * mb, "calls": 1, "calls_pruned_since_start": 5})
    assert over.startswith("3 of 2 MB, 1 call, 5 oldest calls pruned since start OVER LIMIT")
    text = format_status({**_status(0, None), "outputs": {"bytes": 812 * mb, "max_bytes": 51200 * mb, "calls": 17}})
    assert "\n  outputs: 812 of 51200 MB, 17 calls\n" in text


def test_the_analysis_line_shows_how_long_this_runs_calls_made_the_operator_wait() -> None:
    st = _status(0, None)
    assert "restarts 0, clips pending 0" in format_status(st) and "press to verdict" not in format_status(st)
    st["analysis"]["press_to_verdict_s"] = {"calls": 3, "median": 2.34, "max": 3.1}
    assert "clips pending 0, press to verdict median 2.3 s, slowest 3.1 s" in format_status(st)


def test_an_analysis_process_still_warming_up_says_that_a_call_waits_for_it() -> None:
    st = _status(0, None)
    st["analysis"]["ready"] = False
    assert "analysis: pid 43 warming up (a call now waits for it), busy -" in format_status(st)
    st["analysis"]["ready"] = True
    assert "analysis: pid 43 alive, busy -" in format_status(st)
