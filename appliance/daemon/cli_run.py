"""`courtside run`: the appliance daemon (what courtside.service starts)."""

from __future__ import annotations

import argparse

from appliance.config import load_config
from appliance.log import setup_logging


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--socket", help="override daemon.socket (the status/trigger socket)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)  # ConfigError → exit 78: systemd does not restart-loop on it
    if args.socket:
        cfg.daemon.socket = args.socket
    if args.log_level == "info" and (cfg.logging.level != "info" or cfg.logging.modules):
        setup_logging(cfg.logging.level, cfg.logging.modules)
    from appliance.daemon.supervisor import Supervisor

    return Supervisor(cfg).run()
