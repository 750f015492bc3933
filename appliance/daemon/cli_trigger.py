"""`courtside trigger`: ask the running daemon to measure the last moment (as the button does)."""

from __future__ import annotations

import argparse
import json
import time

from appliance.daemon.cli_common import add_socket_argument, socket_path
from appliance.daemon.status_socket import DaemonError, request


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_socket_argument(parser)
    parser.add_argument("--cancel", action="store_true", help="cancel the last trigger (as a long press)")
    parser.add_argument("--wait", action="store_true", help="wait for the verdict and print it")
    parser.add_argument("--timeout", type=float, default=60.0, help="seconds to wait with --wait")
    parser.add_argument("--json", action="store_true", help="print JSON")


def run(args: argparse.Namespace) -> int:
    path = socket_path(args)
    if args.cancel:
        res = request(path, "cancel", source="cli")
        print(json.dumps(res) if args.json else f"cancelled #{res['id']} (was {res['was']})")
        return 0
    res = request(path, "trigger", source="cli")
    if not args.wait:
        print(json.dumps(res) if args.json else f"trigger #{res['id']} queued (position {res['position']})")
        return 0
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline:
        v = request(path, "verdict", n=res["id"])
        if v and v.get("state") in ("done", "failed", "cancelled"):
            if args.json:
                print(json.dumps(v))
            else:
                print(_line(v))
            return 0 if v.get("state") == "done" else 1
        time.sleep(0.2)
    raise DaemonError(f"no verdict for #{res['id']} within {args.timeout:g} s",
                      hint="see `courtside status` for the analysis queue")


def _line(v: dict) -> str:
    from appliance.outputs.calls import verdict_text

    if v.get("state") != "done":
        return f"#{v['id']} {v.get('state')}: {v.get('error') or v.get('reason') or ''}".rstrip(": ")
    d = v.get("distance_to_line_mm")
    text = f"#{v['id']} " + (verdict_text(v["verdict"], d) if d is not None else str(v.get("verdict")))
    if v.get("ci95_mm"):
        lo, hi = v["ci95_mm"]
        text += f"  (95% {lo:+.1f}..{hi:+.1f} mm, camera {v.get('camera')})"
    for key in ("report", "replay"):
        if v.get(key):
            text += f"\n  {key}: {v[key]}"
    return text
