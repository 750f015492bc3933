"""`courtside status`: what the running daemon says about itself."""

from __future__ import annotations

import argparse
import json
from typing import Any

from appliance.daemon.cli_common import add_socket_argument, socket_path
from appliance.daemon.status_socket import request


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_socket_argument(parser)
    parser.add_argument("--json", action="store_true", help="print the status as one JSON object")


def run(args: argparse.Namespace) -> int:
    st = request(socket_path(args), "status")
    if args.json:
        print(json.dumps(st, indent=2, sort_keys=True))
    else:
        print(format_status(st))
    return 0 if st.get("healthy") else 1


def format_status(st: dict[str, Any]) -> str:
    """Human text; the console's `status` shows the same facts (appliance.daemon.backend)."""
    from appliance.console import drops_text, format_verdict
    from appliance.units import format_shutter
    from appliance.daemon.backend import (SupervisorBackend, analysis_line, box_fields, calibration_line, camera_state,
                                          line_check_text, outputs_line, recorder_line)

    lines = [f"courtside: {st['summary']}  (pid {st['pid']}, up {st['uptime_s']:.0f} s, "
             f"{'armed' if st.get('armed') else 'DISARMED'})"]
    for c in st["cameras"]:
        shutter = format_shutter(c["exposure_us"]) if c.get("exposure_us") is not None else "?"
        gain = f"{c['gain_db']:.1f}" if c.get("gain_db") is not None else "?"
        drops = drops_text(c["frames_dropped"], c.get("longest_read_gap_ms"))
        lines.append(f"  camera {c['name']} [{camera_state(c)}]: {c['fps']:.1f} fps, {drops}, "
                     f"shutter {shutter}, gain {gain} dB")
        if c.get("recorder"):
            lines.append(f"    recorder: {recorder_line(c['recorder'])}")
        if c.get("calibration"):
            lines.append(f"    calibration: {calibration_line(c['calibration'])}")
        if c.get("line_check"):
            lines.append(f"    line: {line_check_text(c['line_check'])}")
    box = box_fields(st.get("button_box") or {})
    lines.append("  button box: " + ", ".join(f"{k}={v}" for k, v in box.items()))
    lines.append(f"  analysis: {analysis_line(st['analysis'])}")
    if st.get("outputs"):
        lines.append(f"  outputs: {outputs_line(st['outputs'])}")
    lv = SupervisorBackend._console_verdict(st.get("last_verdict"))
    lines.append("  last verdict: " + (format_verdict(lv) if lv else "none yet"))
    return "\n".join(lines)
