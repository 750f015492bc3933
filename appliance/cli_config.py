"""`courtside config check FILE` — validate a configuration file (exit 0, or 78 with every problem)."""

from __future__ import annotations

import argparse

from appliance.config import describe, load_config
from appliance.errors import EXIT_OK
from appliance.outputs.retention import disks_of


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="check a configuration file and list every problem")
    check.add_argument("file", nargs="?", help="the TOML file (default: --config)")
    check.set_defaults(func=_check)
    keys = sub.add_parser("keys", help="list every setting with its default and meaning")
    keys.set_defaults(func=_keys)


def _check(args: argparse.Namespace) -> int:
    path = args.file or args.config
    cfg = load_config(path)  # ConfigError → exit 78 with the list, printed by the CLI
    cams = ", ".join(f"{c.name} ({c.driver})" for c in cfg.cameras) or "no cameras"
    print(f"{path}: OK — {cams}")
    for warning in disks_of(cfg):  # advice for the installer, not an error: the box runs
        print(f"warning: {warning}")
    from appliance.analysis.calibration import calibration_state

    for cam in cfg.cameras:  # the daemon records without one, but calls nothing from that camera
        st = calibration_state(cam.calibration, cam.width, cam.height)
        if st["state"] == "unusable":
            print(f"warning: camera {cam.name}: its calls cannot be measured: {st['error']} ({st['hint']})")
    return EXIT_OK


def _keys(args: argparse.Namespace) -> int:
    for key, default, doc in describe():
        print(f"{key} = {default!r}    # {doc}")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:  # pragma: no cover - subcommands set func
    return _check(args)
