"""`courtside` — one console script, a subcommand per job.

Each subcommand lives in its own module with two functions:
    add_arguments(parser: argparse.ArgumentParser) -> None   (may add sub-subparsers)
    run(args: argparse.Namespace) -> int                     (or set `func` via set_defaults)
Only the chosen command's module is imported, so `courtside --help` stays fast and the product
never imports `hw_mocks` unless the user asks for simulation (`courtside sim …`).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Sequence

from appliance.errors import EXIT_FAILURE, EXIT_OK, EXIT_USAGE, ConfigError, CourtsideError
from appliance.log import setup_logging

DEFAULT_CONFIG = "/etc/courtside/courtside.toml"

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("appliance.daemon.cli_run", "run the appliance daemon (capture, record, trigger, measure, report)"),
    "status": ("appliance.daemon.cli_status", "ask the running daemon for its status"),
    "trigger": ("appliance.daemon.cli_trigger", "trigger a measurement on the running daemon"),
    "config": ("appliance.cli_config", "check a configuration file"),
    "cameras": ("drivers.cli_cameras", "list, probe, set and grab from cameras"),
    "record": ("appliance.recording.cli_record", "run capture and recording alone"),
    "clip": ("appliance.recording.cli_clip", "cut a playable TS clip out of the recording"),
    "calibrate": ("appliance.analysis.cli_calibrate", "calibrate a camera against the court"),
    "measure": ("appliance.analysis.cli_measure", "measure the bounce in a clip and call it IN or OUT"),
    "calls": ("appliance.outputs.cli_calls", "list the calls the box made, or show all about one (from events.jsonl)"),
    "button": ("firmware_bridge.cli_button", "talk to the trigger button box: handshake, status, LED, watch presses"),
    "sim": ("hw_mocks.cli_sim", "simulated hardware and the synthetic court world"),
}

log = logging.getLogger("courtside.cli")


def build_parser(selected: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="courtside",
        description="Courtside line-calling appliance: one camera per line, IN or OUT to the millimetre.",
    )
    parser.add_argument("--config", default=DEFAULT_CONFIG, help=f"configuration file (default {DEFAULT_CONFIG})")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            importlib.import_module(module).add_arguments(p)
    return parser


def _selected_command(argv: Sequence[str]) -> str | None:
    skip_next = False
    for token in argv:
        if skip_next:
            skip_next = False
            continue
        if token in ("--config", "--log-level"):
            skip_next = True
            continue
        if token.startswith("-"):
            continue
        return token if token in COMMANDS else None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_selected_command(argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: 0 for --help, 2 for usage errors
        return int(exc.code or 0)
    if not args.command:
        parser.print_help()
        return EXIT_USAGE
    setup_logging(args.log_level)
    module = importlib.import_module(COMMANDS[args.command][0])
    func = getattr(args, "func", None) or module.run
    try:
        return int(func(args) or EXIT_OK)
    except ConfigError as exc:
        print(f"courtside: config error: {exc}", file=sys.stderr)
        for problem in exc.problems:
            print(f"  - {problem}", file=sys.stderr)
        return exc.exit_code
    except CourtsideError as exc:
        print(f"courtside: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `courtside … | head`: the reader left; not an error of ours
        sys.stderr.close()
        return EXIT_OK
    except Exception as exc:  # no traceback reaches an operator; the journal keeps it
        log.error("unexpected_error", exc_info=True)
        print(f"courtside: internal error: {exc!r} (details in the log; please report it)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    raise SystemExit(main())
