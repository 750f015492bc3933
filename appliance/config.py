"""The one TOML configuration file, parsed into typed dataclasses.

Every field declares what it allows (`spec(...)`); the loader walks the dataclasses, so a new field
is one line here. Unknown keys, wrong types and out-of-range values are all collected and reported
at once, each naming the key path, the value and what is allowed.

To add a field: add it to the dataclass with `field(default=…, metadata=spec(…))`.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from appliance.errors import ConfigError

DEFAULT_PATH = "/etc/courtside/courtside.toml"


def spec(
    doc: str = "",
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    choices: tuple[Any, ...] | None = None,
) -> dict[str, Any]:
    return {"doc": doc, "minimum": minimum, "maximum": maximum, "choices": choices}


def _f(default: Any, doc: str = "", **kw: Any) -> Any:
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=spec(doc, **kw))
    return field(default=default, metadata=spec(doc, **kw))


# --------------------------------------------------------------------------- sections
@dataclass
class SimConfig:
    """Mocked camera (driver = "mock"): which synthetic world it shows."""

    preset: str = _f("rally", "synthetic world preset", choices=("rally", "begira"))
    seed: int = _f(1, "seed of the synthetic world", minimum=0)
    viewpoint: str = _f("a", "which simulated camera position", choices=("a", "b"))
    period_s: float = _f(4.0, "seconds between simulated shots", minimum=1.0, maximum=60.0)
    world_t0_ns: int = _f(0, "CLOCK_MONOTONIC ns of the world's time 0, shared by every mock camera (0: when the first one starts)", minimum=0)
    knock_deg: float = _f(0.0, "the camera's mount knocked by this much (degrees, tipped about its x axis) since its "
                          "calibration was made: what the line check must find", minimum=-10.0, maximum=10.0)


@dataclass
class CameraConfig:
    name: str = _f("cam0", "short name used on the console and in paths")
    driver: str = _f("v4l2", "camera driver", choices=("v4l2", "aravis", "mock"))
    address: str = _f("", "V4L2 device path (/dev/v4l/by-id/…), Aravis IP address or device id")
    width: int = _f(1280, "frame width in pixels", minimum=64, maximum=8192)
    height: int = _f(720, "frame height in pixels", minimum=64, maximum=8192)
    fps: float = _f(50.0, "frames per second", minimum=1.0, maximum=1000.0)
    exposure_us: float = _f(2000.0, "shutter time in µs (1/500 s = 2000)", minimum=1.0, maximum=1_000_000.0)
    gain_db: float = _f(0.0, "sensor gain in dB", minimum=0.0, maximum=48.0)
    pixel_format: str = _f("auto", "pixel format", choices=("auto", "GREY", "YUYV", "UYVY", "NV12", "MJPG", "Mono8"))
    field_split: bool = _f(False, "split interlaced frames into fields (1080i50 → 50 fields/s)")
    packet_size: int = _f(1500, "GigE Vision packet size in bytes", minimum=576, maximum=9000)
    heartbeat_timeout_ms: int = _f(0, "GigE Vision only: how long the camera waits for the box's heartbeat before it drops the box and stops streaming (0: the camera's own, usually 3000)", minimum=0, maximum=600_000)
    # 32 frames: 640 ms at 50 fps that the capture thread may fall behind (a CPU or host stall)
    # before the sensor overwrites frames. At 720p GREY that is ~30 MB of driver memory.
    buffers: int = _f(32, "frames the camera's driver holds until the capture thread reads them: capture may fall behind by buffers/fps seconds before frames are lost (a V4L2 driver may grant fewer; Aravis adds the recorder queue's depth)", minimum=4, maximum=1024)
    trigger_mode: str = _f("free", "acquisition trigger", choices=("free", "software", "line0"))
    line: str = _f("main", "which court line this camera watches")
    calibration: str = _f("", "calibration file written by `courtside calibrate` (empty: not calibrated)")
    usb_reset: bool = _f(True, "reset the USB port of a hung USB camera")
    gain_db_per_unit: float = _f(0.1, "V4L2 only: dB per step of the camera's gain control (V4L2 defines no unit)", minimum=0.001, maximum=10.0)
    sim: SimConfig = field(default_factory=SimConfig)


@dataclass
class RecordingConfig:
    dir: str = _f("/var/lib/courtside/recordings", "where the TS segments and indexes go")
    segment_s: float = _f(60.0, "length of one TS segment file", minimum=2.0, maximum=3600.0)
    gop_s: float = _f(0.5, "keyframe interval (a window starts at the keyframe before it)", minimum=0.04, maximum=10.0)
    # ultrafast + zerolatency: on 2 cores 1080p50 needs ~9 ms of CPU a frame with it (CRF 20)
    # against ~14 (superfast) and ~17 (veryfast), the headroom that keeps 1080p50 at 2x real time
    # and two 720p50 cameras in real time while an analysis runs.
    # zerolatency: no lookahead, so a frame is in the file as soon as it is encoded (kill -9
    # loses only the queue) and sliced threads let the reader decode a frame on both cores.
    preset: str = _f(
        "ultrafast",
        "x264 preset",
        choices=("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow"),
    )
    tune: str = _f("zerolatency", "x264 tune ('' = none)", choices=("", "zerolatency", "film", "grain", "fastdecode"))
    # CRF 20. CRF 23 was measured (2026-12-17): on a noisy picture (the begira world at 1/500 s,
    # 720p50) ~31 Mbit/s against ~58, ~27 % less encode CPU and half the decode CPU of every
    # measurement (3.9 against 7.3 ms a frame), and the accuracy bench held within its noise
    # (dev seeds 2040-2159: mean 2.81 -> 2.51 mm; held out 1000-1199: 2.40 -> 2.31 mm, median
    # 1.57 -> 1.85); but the centres of balls under 5 px lost 0.05 px RMS (detector +0.046 px,
    # bootstrap 95 % +0.029..+0.062, on 32 dev bounces), and CRF 26 lost accuracy outright
    # (dev: 3.06 mm). Again on 2026-12-18: begira dev 2.74 -> 2.47, held out 2.48 -> 2.27 mm (both
    # within the noise), but the two-camera rally at 640x360 (small balls) 3.64 -> 3.97 mm, and one
    # wrong call. The call comes before the bytes: CRF 23 is for a box that must keep more hours on
    # its disk (deployment.md).
    crf: int = _f(20, "x264 constant rate factor (lower = better)", minimum=0, maximum=51)
    # CAVLC: on a noisy picture (the begira world at 1/500 s: ~50 Mbit/s at 720p50, CRF 20) the
    # entropy coder is most of the work, and CABAC takes ~1.8x the encode CPU and ~2.5x the decode
    # CPU (the decode is the first stage of every measurement) for ~18 % fewer bytes; on a clean
    # picture (~6 Mbit/s) the two cost the same. The decoded pictures are the same bit for bit
    # (ultrafast's mode decision does not use the coder's costs).
    entropy: str = _f("cavlc", "H.264 entropy coder (cavlc: faster to write and read; cabac: ~18 % smaller)",
                      choices=("cavlc", "cabac"))
    bitrate_kbps: int = _f(0, "target bitrate instead of CRF (0 = use crf)", minimum=0, maximum=200_000)
    max_bytes: int = _f(200 * 1024**3, "disk ring: total bytes of recordings kept", minimum=10 * 1024**2)
    max_age_h: float = _f(72.0, "disk ring: delete closed segments older than this", minimum=0.01)
    min_free_mb: int = _f(1024, "disk ring: keep at least this much free space", minimum=0)
    queue_frames: int = _f(50, "frames buffered between capture and encoder", minimum=2, maximum=10_000)


@dataclass
class TriggerConfig:
    port: str = _f("/dev/courtside-button", "serial port of the button box ('' = none; 'sim' = virtual box)")
    baud: int = _f(115200, "serial speed", choices=(9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600))
    before_s: float = _f(3.0, "seconds of recording before the press that are measured", minimum=0.2, maximum=30.0)
    after_s: float = _f(0.5, "seconds after the press that are waited for and measured", minimum=0.0, maximum=10.0)
    heartbeat_timeout_s: float = _f(3.0, "no heartbeat for this long = button box lost", minimum=0.5, maximum=60.0)


@dataclass
class ConsoleConfig:
    port: str = _f("/dev/courtside-console", "serial port of the operator console ('' = none; 'sim' = pty)")
    baud: int = _f(115200, "serial speed", choices=(9600, 19200, 38400, 57600, 115200, 230400))


@dataclass
class CourtConfig:
    sport: str = _f("pelota", "sport (sets nothing by itself; for reports)", choices=("pelota", "padel", "tennis", "tabletennis", "other"))
    line_width_mm: float = _f(50.0, "painted line width", minimum=1.0, maximum=500.0)
    ball_diameter_mm: float = _f(63.0, "ball diameter (pelota 63, tennis 67, table tennis 40)", minimum=10.0, maximum=300.0)
    contact_radius_mm: float = _f(12.0, "radius of the ball's contact mark on the court", minimum=0.0, maximum=150.0)
    line_touch: str = _f("in", "a ball touching the line is", choices=("in", "out"))


@dataclass
class AnalysisConfig:
    method: str = _f("ballistic", "bounce measurement method", choices=("ballistic", "begira2d"))
    model: str = _f("", "ONNX ball detector (empty: the shipped model)")
    centre_model: str = _f("", "ONNX ball centre network, the second look at the tracked ball (empty: the shipped model)")
    threads: int = _f(1, "onnxruntime threads", minimum=1, maximum=64)
    nice: int = _f(10, "CPU niceness of the analysis process (capture never waits for it)", minimum=0, maximum=19)
    max_queue: int = _f(16, "triggers waiting for analysis", minimum=1, maximum=1000)
    refine_track: bool = _f(True, "refine the ball's track with a moving-sphere fit (needs each frame's exposure)")
    fit_processes: int = _f(0, "processes for the refinement's per-point fits (0: one per CPU core; 1: in the analysis process)",
                            minimum=0, maximum=64)
    joint_fit: bool = _f(True, "fit one flight to the centres of every camera that saw the bounce (false: average the cameras' own calls)")
    camera_sync_ms: float = _f(1.0, "how far apart the cameras' frame clocks may be; the joint fit allows an offset this size",
                               minimum=0.01, maximum=20.0)
    # On the begira scenes (bench_line_check) the check reads 0.5 mm on average on a camera as
    # calibrated, and a mount tipped 0.02, 0.05 and 0.1 degrees moves it by 2.3, 6.7 and 14 mm.
    line_moved_mm: float = _f(5.0, "after each call, check that the painted line lies where the calibration puts it; "
                              "a camera whose line is farther off than this is announced as moved (0 = no check)",
                              minimum=0.0, maximum=500.0)
    # It decodes only the last seconds' keyframes (5 frames a camera), and a trigger stops it
    # between cameras: a press waits for at most one camera's few frames.
    line_check_every_s: float = _f(600.0, "between calls, check the line on the live recording this often (and soon "
                                   "after start), so a camera knocked meanwhile is said before the next call "
                                   "(0 = only after calls)", minimum=0.0, maximum=86400.0)


@dataclass
class OutputsConfig:
    dir: str = _f("/var/lib/courtside/events", "events.jsonl, report pictures and replay clips")
    report: bool = _f(True, "write the report PNG")
    replay: bool = _f(True, "write the virtual replay clip")
    replay_width: int = _f(1920, "replay clip width", minimum=320, maximum=3840)
    replay_height: int = _f(1080, "replay clip height", minimum=180, maximum=2160)
    replay_fps: float = _f(50.0, "replay clip frame rate", minimum=10.0, maximum=120.0)
    keep_window: bool = _f(True, "keep each call's footage beside its report (every camera's window as a TS clip "
                           "with its index, and the calibration used), after the recording ring has moved on")
    # ~45 MB a call with two 720p cameras (their windows, the 1080p replay clip, the report):
    # 50 GB holds ~1000 calls' footage, and their pictures and clips far longer (outputs.retention)
    max_mb: int = _f(51200, "keep this directory under this many MB: the oldest calls' footage goes first, then "
                     "their replay clips and reports; events.jsonl is never deleted (0 = no limit)", minimum=0)


@dataclass
class DaemonConfig:
    socket: str = _f("/run/courtside/courtside.sock", "unix socket for `courtside status` / `courtside trigger`")
    watchdog_no_frames_s: float = _f(5.0, "reopen a camera that delivered no frame for this long", minimum=0.5, maximum=600.0)
    reopen_backoff_max_s: float = _f(30.0, "longest wait between reopen attempts", minimum=0.5, maximum=3600.0)


@dataclass
class LoggingConfig:
    level: str = _f("info", "log level", choices=("debug", "info", "warning", "error"))
    modules: dict = _f({}, "per-module log levels, e.g. {\"appliance.recording\" = \"debug\"}")


@dataclass
class Config:
    cameras: list[CameraConfig] = field(default_factory=list)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    console: ConsoleConfig = field(default_factory=ConsoleConfig)
    court: CourtConfig = field(default_factory=CourtConfig)
    analysis: AnalysisConfig = field(default_factory=AnalysisConfig)
    outputs: OutputsConfig = field(default_factory=OutputsConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    source: str = field(default="", metadata={"internal": True})  # the file it came from

    def camera(self, name: str) -> CameraConfig:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        known = ", ".join(c.name for c in self.cameras) or "none configured"
        raise ConfigError(f"no camera named {name!r}", hint=f"configured cameras: {known}")


# --------------------------------------------------------------------------- loading
_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false", dict: "a table"}


def _type_ok(expected: type, value: Any) -> bool:
    if expected is bool:
        return isinstance(value, bool)
    if expected is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if expected is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, expected)


def _build(cls: type, data: Any, path: str, problems: list[str]) -> Any:
    if not isinstance(data, dict):
        problems.append(f"{path}: expected a table, got {data!r}")
        return cls()
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    for key in data:
        if key not in fields:
            problems.append(f"{path}.{key}: unknown key; allowed keys: {', '.join(fields)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in data:
            continue
        value = data[name]
        key_path = f"{path}.{name}" if path else name
        hint = hints[name]
        origin = typing.get_origin(hint)
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _build(hint, value, key_path, problems)
        elif origin is list:
            (item_cls,) = typing.get_args(hint)
            if not isinstance(value, list):
                problems.append(f"{key_path}: expected a list of tables ([[{key_path}]]), got {value!r}")
                continue
            kwargs[name] = [_build(item_cls, item, f"{key_path}[{i}]", problems) for i, item in enumerate(value)]
        else:
            expected = origin or hint
            if isinstance(expected, types.UnionType):  # not used yet; keep the loader honest
                expected = object
            if not _type_ok(expected, value):
                problems.append(f"{key_path}: {value!r} is not {_TYPE_NAMES.get(expected, expected.__name__)}")
                continue
            problem = _check_range(f.metadata, value)
            if problem:
                problems.append(f"{key_path}: {value!r} {problem}")
                continue
            kwargs[name] = float(value) if expected is float else value
    try:
        return cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - a programming error in the dataclasses
        problems.append(f"{path}: {exc}")
        return cls()


def _check_range(meta: Any, value: Any) -> str | None:
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        return "is not allowed; allowed: " + ", ".join(repr(c) for c in choices)
    lo, hi = meta.get("minimum"), meta.get("maximum")
    if lo is not None and value < lo:
        return f"is too small; allowed: {lo:g}" + (f"..{hi:g}" if hi is not None else " or more")
    if hi is not None and value > hi:
        return f"is too large; allowed: " + (f"{lo:g}..{hi:g}" if lo is not None else f"up to {hi:g}")
    return None


def field_bounds(section: type, name: str) -> tuple[float | None, float | None]:
    """(minimum, maximum) of a config key, for a command-line option that stands in for it."""
    meta = next(f.metadata for f in dataclasses.fields(section) if f.name == name)
    return meta.get("minimum"), meta.get("maximum")


MIN_HEARTBEAT_TIMEOUT_MS = 2000  # Aravis's heartbeat thread reads the camera once a second


def _check_whole(cfg: Config, problems: list[str]) -> None:
    names = [c.name for c in cfg.cameras]
    for i, cam in enumerate(cfg.cameras):
        if names.count(cam.name) > 1:
            problems.append(f"cameras[{i}].name: {cam.name!r} is used by more than one camera; names must be unique")
        if not cam.name or not all(ch.isalnum() or ch in "-_" for ch in cam.name):
            problems.append(f"cameras[{i}].name: {cam.name!r} must be letters, digits, '-' or '_'")
        if cam.driver in ("v4l2", "aravis") and not cam.address:
            problems.append(f"cameras[{i}].address: empty; a {cam.driver} camera needs a device path or address")
        if 0 < cam.heartbeat_timeout_ms < MIN_HEARTBEAT_TIMEOUT_MS:
            problems.append(f"cameras[{i}].heartbeat_timeout_ms: {cam.heartbeat_timeout_ms} is too short; allowed: 0 "
                            f"(the camera's own) or at least {MIN_HEARTBEAT_TIMEOUT_MS} (Aravis sends a heartbeat every second)")
    levels = ("debug", "info", "warning", "error")
    for module, level in cfg.logging.modules.items():
        if level not in levels:
            problems.append(f"logging.modules.{module}: {level!r} is not allowed; allowed: " + ", ".join(map(repr, levels)))
    if cfg.court.contact_radius_mm > cfg.court.ball_diameter_mm / 2:
        problems.append(
            f"court.contact_radius_mm: {cfg.court.contact_radius_mm:g} is larger than the ball's radius "
            f"({cfg.court.ball_diameter_mm / 2:g} mm)"
        )


def parse_config(data: dict[str, Any], source: str = "<memory>") -> Config:
    """Build a Config from already-parsed TOML data; raises ConfigError listing every problem."""
    problems: list[str] = []
    cfg = _build(Config, data, "", problems)
    # Top-level keys have no leading path: strip the "." the generic walker adds.
    problems = [p[1:] if p.startswith(".") else p for p in problems]
    _check_whole(cfg, problems)
    cfg.source = source
    if problems:
        raise ConfigError(
            f"{source}: {len(problems)} problem{'s' if len(problems) != 1 else ''} in the configuration",
            hint="fix each key listed and run `courtside config check FILE` again",
            problems=problems,
        )
    return cfg


def load_config_if_present(path: str | Path | None) -> Config | None:
    """The configuration at `path` when a file is there, else None: for commands that work
    without one (the global --config names /etc/courtside/courtside.toml on any machine)."""
    if not path or not Path(path).exists():
        return None
    return load_config(path)


def load_config(path: str | Path = DEFAULT_PATH) -> Config:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"configuration file {p} does not exist",
            hint="copy examples/courtside.toml there or pass --config FILE",
        ) from None
    except OSError as exc:
        raise ConfigError(f"cannot read configuration file {p}: {exc.strerror}", hint="check its permissions") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}", hint="fix the syntax at the line named", problems=[str(exc)]) from None
    return parse_config(data, str(p))


def describe() -> list[tuple[str, Any, str]]:
    """(key path, default, doc) of every setting: for documentation and `config check --list`."""
    out: list[tuple[str, Any, str]] = []

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            hint = hints[f.name]
            key = f"{prefix}{f.name}"
            if dataclasses.is_dataclass(hint):
                walk(hint, key + ".")
            elif typing.get_origin(hint) is list:
                walk(typing.get_args(hint)[0], key + "[].")
            else:
                default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
                out.append((key, default, f.metadata.get("doc", "")))

    walk(Config, "")
    return out
