"""What `courtside status` and `courtside trigger` share: finding the daemon's socket."""

from __future__ import annotations

import argparse
import os

from appliance.config import DaemonConfig, load_config
from appliance.errors import ConfigError


def add_socket_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--socket", help="the daemon's socket (default: daemon.socket of --config)")


def socket_path(args: argparse.Namespace) -> str:
    if args.socket:
        return str(args.socket)
    try:
        return load_config(args.config).daemon.socket
    except ConfigError:
        # A shell user may not be able to read the daemon's config: fall back to the default path.
        if os.path.exists(args.config):
            raise
        return DaemonConfig().socket
