"""`courtside calls [ID]`: the calls the box made, from events.jsonl; with an ID, everything about
one call (its press, the cameras' measurements, its files and the command that makes it again).
Reads the outputs directory only: it works with the daemon stopped, or on a copy of the directory."""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

from appliance.errors import UsageError
from appliance.outputs.calls import Call, call_line, file_state, find_call, latest_calls, verdict_line
from appliance.outputs.events import EVENTS_FILE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("id", nargs="?", type=int, help="one call's number (#N on the console): all about it")
    parser.add_argument("--dir", help="the outputs directory (default: outputs.dir of --config)")
    parser.add_argument("--last", type=int, default=20, help="how many of the latest calls to list (default 20; 0 = all)")
    parser.add_argument("--json", action="store_true", help="print the calls' lines of events.jsonl, as a JSON list")
    parser.add_argument("--export", metavar="DIR", help="with ID: copy the call's files and its events.jsonl lines "
                        "into DIR (for an appeal: a USB stick, a mail), with the command that measures it again there")


def _directory(args: argparse.Namespace) -> Path:
    if args.dir:
        return Path(args.dir)
    from appliance.config import OutputsConfig, load_config_if_present

    cfg = load_config_if_present(getattr(args, "config", None))
    return Path(cfg.outputs.dir if cfg is not None else OutputsConfig().dir)


def _when(wall_time: float | None) -> str:
    if wall_time is None:
        return "?"
    return datetime.datetime.fromtimestamp(wall_time).astimezone().strftime("%Y-%m-%d %H:%M:%S")


def run(args: argparse.Namespace) -> int:
    d = _directory(args)
    if not (d / EVENTS_FILE).is_file():
        raise UsageError(f"no {EVENTS_FILE} in {d}",
                         hint="give the outputs directory with --dir, or the daemon's config with --config")
    if args.id is not None:
        c = find_call(d / EVENTS_FILE, args.id)
        if c is None:
            raise UsageError(f"no call #{args.id} in {d / EVENTS_FILE}", hint="`courtside calls` lists them")
        if args.export:
            print("\n".join(export(c, d, Path(args.export))))
            return 0
        print(json.dumps(c.lines, indent=2, sort_keys=True) if args.json else "\n".join(describe(c)))
        return 0
    if args.export:
        raise UsageError("--export needs the number of the call to export", hint="courtside calls N --export DIR")
    chosen = latest_calls(d / EVENTS_FILE, args.last)
    if args.json:
        print(json.dumps([line for c in chosen for line in c.lines], indent=2, sort_keys=True))
        return 0
    if not chosen:
        print(f"no calls yet in {d / EVENTS_FILE}")
    for c in chosen:
        print(f"{_when(c.wall_time)}  {c.source:<7}  {call_line(c)}")
    return 0


def describe(c: Call) -> list[str]:
    """All about one call, a line a fact."""
    v = c.verdict or {}
    lines = [verdict_line(c.id, v) if v else f"#{c.id} not called yet (the daemon may still be measuring it)"]
    press = f"pressed {_when(c.wall_time)} ({c.source})"
    if v.get("press_to_verdict_s") is not None:  # the supervisor's clock: queue and process hop included
        press += f", called {v['press_to_verdict_s']:.1f} s later"
    elif v.get("timings_ms", {}).get("trigger_to_verdict") is not None:  # calls before 2026-12-18: the analysis alone
        press += f", measured in {v['timings_ms']['trigger_to_verdict'] / 1e3:.1f} s"
    if v.get("recovered"):
        press += ", by the daemon's next start"
    lines.append("  " + press)
    if v.get("hint") and v.get("verdict") in ("NOT_MEASURED", "ERROR"):
        lines.append(f"  {v['hint']}")
    for cam in v.get("cameras") or []:
        b = cam.get("bounce") or {}
        what = (f"{cam.get('verdict')} {b['distance_to_line_mm']:+.1f} mm "
                f"(95% {b['ci95_mm'][0]:+.1f}..{b['ci95_mm'][1]:+.1f})" if b.get("distance_to_line_mm") is not None
                else f"{cam.get('verdict')}" + (f": {cam['reason']}" if cam.get("reason") else ""))
        lines.append(f"  camera {cam.get('camera')}: {cam.get('frames')} frames, {what}")
    checks = (c.line_check or {}).get("cameras") or {}
    if checks:
        lines.append("  the line against each camera's calibration: " + ", ".join(
            f"{cam} {ck['offset_mm']:+.1f} mm" if ck.get("offset_mm") is not None else f"{cam} not seen"
            for cam, ck in checks.items()))
    if v.get("joint_refused"):
        lines.append(f"  joint fit refused: {v['joint_refused']}")
    for cancel in c.cancels:
        lines.append(f"  cancelled from the {cancel.get('source', '?')}")
    for kind, paths in c.files().items():
        state = file_state(c, paths)
        lines.append(f"  {kind}: " + ", ".join(paths) + ("" if state == "here" else f"  ({state})"))
    if c.replay and c.replay.get("kind") == "replay_failed":
        lines.append(f"  replay clip not made: {c.replay.get('error')}"
                     + (f"; make it with: {c.replay['remake']}" if c.replay.get("remake") else ""))
    w = c.window or {}
    for cam, err in (w.get("errors") or {}).items():
        lines.append(f"  footage of camera {cam} not kept: {err}")
    if w.get("measure"):
        state = file_state(c, c.files().get("footage", []))
        lines.append("  measure it again: " + w["measure"] + ("" if state == "here" else f"  (its footage is {state})"))
    return lines


def export(c: Call, directory: Path, dest: Path) -> list[str]:
    """Copy the call's files that are still there, and its lines of events.jsonl, into `dest`;
    returns what to print: what was copied, what was not there, and the measure command with the
    copies' paths."""
    import shutil

    from appliance.outputs.events import EventLog

    if dest.exists() and any(dest.iterdir()):
        raise UsageError(f"{dest} is not empty", hint="give a new or empty directory to export into")
    try:
        dest.mkdir(parents=True, exist_ok=True)
        copied: dict[str, str] = {}
        out = [f"#{c.id} exported to {dest}"]
        for kind, paths in c.files().items():
            for p in paths:
                if Path(p).is_file():
                    copied[p] = str(dest / Path(p).name)
                    shutil.copy2(p, copied[p])
                    out.append(f"  {kind}: {copied[p]}")
                else:
                    out.append(f"  {kind}: {p} is not there ({file_state(c, [p])})")
        log = EventLog(dest)
        for line in c.lines:  # the lines name the copies, so the exported directory stands on its own
            log.append(_renamed(line, copied))
    except OSError as exc:
        raise UsageError(f"cannot export into {dest}: {exc.strerror}", hint="check the free space and that you may write there") from None
    out.append(f"  events: {log.path} (the call's lines)")
    measure = (c.window or {}).get("measure")
    clips = c.files().get("footage", [])
    if measure and clips and all(p in copied for p in clips):
        out.append("  measure it again: " + _renamed(c.window or {}, copied)["measure"])
    return out


def _renamed(line: dict, copied: dict[str, str]) -> dict:
    """The line with every path of a copied file (a value, or a word of a command) the copy's."""
    import shlex

    def swap(value):
        if isinstance(value, str):
            if value in copied:
                return copied[value]
            if value.startswith("courtside ") and any(p in value for p in copied):
                return shlex.join(copied.get(t, t) for t in shlex.split(value))
            return value
        if isinstance(value, dict):
            return {k: swap(v) for k, v in value.items()}
        if isinstance(value, list):
            return [swap(v) for v in value]
        return value

    return {**swap(line), **({"exported_from": str(Path(next(iter(copied))).parent)} if copied else {})}

