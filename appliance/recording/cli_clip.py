"""`courtside clip CAM --last 3s [--until TIME] --out clip.ts`: cut a playable TS out of the recording."""

from __future__ import annotations

import argparse
import datetime as dt
import re
from pathlib import Path

from appliance.errors import UsageError
from appliance.recording.clip import write_clip
from appliance.recording.errors import NoRecording
from appliance.recording.index import IndexRecord
from appliance.recording.reader import latest_record, wall_to_t_ns
from appliance.units import parse_duration_s


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("camera", help="camera name (as in the config)")
    parser.add_argument("--last", default="3s", help="window length before --until (default 3s)")
    parser.add_argument(
        "--until",
        default="latest",
        help="end of the window: 'latest' (newest recorded frame, default), a wall-clock time "
        "(HH:MM:SS[.fff] today, or ISO 8601 date and time; also finds recordings from before the last "
        "boot), 'latest-2s' (relative), or 't_ns=N' (sensor clock, this boot)",
    )
    parser.add_argument("--out", required=True, help="output .ts file (a .idx index is written beside it)")
    parser.add_argument("--dir", help="recordings directory (default: recording.dir from --config)")
    parser.add_argument("--config", default=argparse.SUPPRESS, help="configuration file")


def parse_until(text: str, latest: IndexRecord) -> int:
    """The end of the window on the sensor clock (t_ns)."""
    t = text.strip()
    if t.startswith("t_ns="):
        try:
            return int(t[5:])
        except ValueError:
            pass
    elif t == "latest":
        return latest.t_ns
    elif t.startswith("latest-"):
        return latest.t_ns - int(parse_duration_s(t[7:]) * 1e9)
    else:
        when = _parse_wall(t)
        if when is not None:
            return wall_to_t_ns(latest, int(when.timestamp() * 1e9))
    raise UsageError(
        f"cannot read --until {text!r}",
        hint="use latest, latest-2s, 14:03:07.5, 2024-05-01T14:03:07 or t_ns=123456789",
    )


def _parse_wall(text: str) -> dt.datetime | None:
    if re.fullmatch(r"\d{1,2}:\d{2}(:\d{2}(\.\d+)?)?", text):
        clock = dt.time.fromisoformat(text if text.count(":") == 2 else text + ":00")
        return dt.datetime.combine(dt.date.today(), clock).astimezone()
    try:
        when = dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    return when if when.tzinfo else when.astimezone()


def _recordings_dir(args: argparse.Namespace) -> str:
    if args.dir:
        return args.dir
    from appliance.config import load_config
    from appliance.cli import DEFAULT_CONFIG

    return load_config(getattr(args, "config", None) or DEFAULT_CONFIG).recording.dir


def wall_until_ns(text: str) -> int | None:
    """A wall-clock --until as CLOCK_REALTIME ns, or None for the sensor-clock forms."""
    t = text.strip()
    if t.startswith(("t_ns=", "latest")):
        return None
    when = _parse_wall(t)
    return None if when is None else round(when.timestamp() * 1e9)


def run(args: argparse.Namespace) -> int:
    rec_dir = _recordings_dir(args)
    length_s = parse_duration_s(args.last)
    if length_s <= 0:
        raise UsageError("--last must be longer than 0 s", hint="e.g. --last 3s")
    wall_to = wall_until_ns(args.until)
    if wall_to is not None:
        # By wall-clock time: the records' wall_ns, over every boot's segments (sensor times of an
        # earlier boot are not comparable with this one's).
        info = write_clip(rec_dir, args.camera, wall_to - int(length_s * 1e9), wall_to, Path(args.out), by_wall=True)
    else:
        latest = latest_record(rec_dir, args.camera)
        if latest is None:
            raise NoRecording(
                f"nothing recorded for camera {args.camera} in {rec_dir} since this boot",
                hint="start `courtside run` or `courtside record` and check the camera name; for a recording "
                "from before the last boot give --until as a wall-clock time",
            )
        t_to = parse_until(args.until, latest)
        info = write_clip(rec_dir, args.camera, t_to - int(length_s * 1e9), t_to, Path(args.out))
    span_s = (info.last.t_ns - info.first.t_ns) / 1e9
    print(f"{info.path}: {info.frames} frames, {span_s:.2f} s from keyframe seq {info.first.seq} "
          f"to seq {info.last.seq}, {info.bytes} bytes (index {info.index_path})")
    return 0
