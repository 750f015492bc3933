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
    """Human text: the console's `status` (appliance.console.format_status of backend.console_view),
    under a header with the daemon's pid, uptime and arming."""
    from appliance.console import format_status as console_lines
    from appliance.daemon.backend import console_view

    view = console_view(st)
    lines = [f"courtside: {st['summary']}  (pid {st['pid']}, up {st['uptime_s']:.0f} s, "
             f"{'armed' if st.get('armed') else 'DISARMED'})"]
    body = console_lines(view)
    if body and body[0] == view["summary"]:
        body = body[1:]  # in the header
    lines += ["  " + line for line in body if not line.startswith("armed: ")]
    return "\n".join(lines)
