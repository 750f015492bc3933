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


def _num(v: Any, fmt: str = "{:g}") -> str:
    return "-" if v is None else fmt.format(v)


def format_status(st: dict[str, Any]) -> str:
    """Human text; the console's `status` shows the same lines."""
    lines = [f"courtside: {st['summary']}  (pid {st['pid']}, up {st['uptime_s']:.0f} s, "
             f"{'armed' if st.get('armed') else 'DISARMED'})"]
    for c in st["cameras"]:
        lines.append(
            f"  camera {c['name']}: {c['state']}, {c['fps']:.1f} fps, delivered {c['frames_delivered']}, "
            f"dropped {c['frames_dropped']}, shutter {_num(c['exposure_us'], '{:.0f}')} us, "
            f"gain {_num(c['gain_db'], '{:.1f}')} dB, reopens {c['reopens']}"
            + (f", last error: {c['last_error']}" if c.get("last_error") and c["state"] != "streaming" else "")
        )
        r = c.get("recorder")
        if r:
            free_gb = (r.get("disk_free_bytes") or 0) / 1e9
            lines.append(
                f"    recorder: segment {r.get('segment_path')}, queue {r.get('queue_depth')}/{r.get('queue_capacity')}, "
                f"written {r.get('frames_written')}, dropped {r.get('dropped_by_queue', 0) + r.get('dropped_disk_full', 0)}, "
                f"disk free {free_gb:.1f} GB" + (" DISK FULL" if r.get("disk_full") else "")
            )
    b = st.get("button_box") or {}
    lines.append("  button box: " + ", ".join(f"{k} {v}" for k, v in b.items() if not isinstance(v, (dict, list))))
    a = st["analysis"]
    lines.append(f"  analysis: pid {a['pid']} {'alive' if a['alive'] else 'DOWN'}, busy {a['busy'] or '-'}, "
                 f"queue {a['queue']}/{a['queue_capacity']}, done {a['done']}, restarts {a['restarts']}")
    lv = st.get("last_verdict")
    if lv:
        d = lv.get("distance_to_line_mm")
        lines.append(f"  last verdict: #{lv['id']} {lv.get('verdict')}"
                     + (f" {d:+.1f} mm" if d is not None else "") + (f" ({lv.get('camera')})" if lv.get("camera") else ""))
    else:
        lines.append("  last verdict: none yet")
    return "\n".join(lines)
