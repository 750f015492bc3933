"""`courtside cameras list | probe CAM | set CAM … | grab CAM …`

CAM is a camera name from the configuration, a V4L2 device path (/dev/video0,
/dev/v4l/by-id/…) or an Aravis IP address / device id. `--sim` runs everything against the
simulated box (hw_mocks/sim_box.py: a UVC camera at /dev/video0, a 1080i SDI card at /dev/video2,
the USB bus with the button box) through the real drivers.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import os
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Iterator

from appliance.config import CameraConfig, Config, load_config
from appliance.errors import ConfigError, CourtsideError, HardwareUnavailable, UsageError
from appliance.units import format_shutter, parse_duration_s, parse_fps, parse_gain_db, parse_shutter_us
from drivers.base import Camera, CameraError
from drivers.factory import open_camera


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sim", action="store_true", help="use the simulated box (fake V4L2 devices and USB bus)")
    sub = parser.add_subparsers(dest="cameras_command", metavar="ACTION", required=True)
    sub.add_parser("list", help="V4L2 nodes, configured cameras, USB devices and their speeds")
    p = sub.add_parser("probe", help="formats, sizes and control ranges of a camera")
    p.add_argument("cam", metavar="CAM", help="configured camera name, device path or Aravis address")
    p = sub.add_parser("set", help="set shutter, gain, frame rate and print what the camera applied")
    p.add_argument("cam", metavar="CAM")
    p.add_argument("--shutter", help="1/500, 2000us, 2ms")
    p.add_argument("--gain", help="gain in dB, e.g. 6dB")
    p.add_argument("--fps", help="frames per second, e.g. 50")
    p = sub.add_parser("grab", help="save frames as PNG plus a JSON of their metadata")
    p.add_argument("cam", metavar="CAM")
    p.add_argument("-n", "--count", type=int, default=10, help="number of frames (default 10)")
    p.add_argument("--out", default="grab", help="output directory (default ./grab)")
    p.add_argument("--timeout", default="2s", help="longest wait for one frame (default 2s)")
    p.add_argument("--split-fields", action="store_true", help="interlaced source: one half-height frame per field")


def run(args: argparse.Namespace) -> int:
    with _environment(args.sim) as env:
        action = {"list": _list, "probe": _probe, "set": _set, "grab": _grab}[args.cameras_command]
        return action(args, env)


# --------------------------------------------------------------------------- environment
class _Env:
    def __init__(self, usb_backend: Any = None, sysfs_root: str | None = None) -> None:
        self.usb_backend = usb_backend
        self.sysfs_root = sysfs_root


@contextlib.contextmanager
def _environment(sim: bool) -> Iterator[_Env]:
    if not sim:
        yield _Env()
        return
    from hw_mocks.sim_box import SimBox  # simulation only, on request

    with SimBox() as box:
        yield _Env(box.usb, box.sysfs_root)


def _config(args: argparse.Namespace, required: bool) -> Config | None:
    try:
        return load_config(args.config)
    except ConfigError:
        if required or Path(args.config).exists():
            raise
        return None


def _is_address(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
        return True
    except ValueError:
        return False


def resolve_camera(args: argparse.Namespace, cam: str) -> CameraConfig:
    """CAM → a CameraConfig: a device path, an IP address, or a configured camera's name."""
    if cam.startswith("/dev/"):
        # Keep the device's current size and rate; let `set`/`grab` change only what is asked.
        return CameraConfig(name=os.path.basename(cam), driver="v4l2", address=cam, width=0, height=0, fps=0.0)
    if _is_address(cam):
        return CameraConfig(name=cam.replace(".", "_"), driver="aravis", address=cam, width=0, height=0, fps=0.0)
    cfg = _config(args, required=False)
    if cfg is None:
        raise UsageError(
            f"{cam!r} is not a device path or address, and there is no configuration file {args.config}",
            hint="give /dev/videoN, /dev/v4l/by-id/…, an IP address, or --config FILE with [[cameras]]",
        )
    return cfg.camera(cam)


def _open(args: argparse.Namespace, apply_controls: bool) -> tuple[Camera, CameraConfig]:
    cam_cfg = resolve_camera(args, args.cam)
    if getattr(args, "split_fields", False):
        cam_cfg = replace(cam_cfg, field_split=True)
    camera = open_camera(cam_cfg, apply_controls=apply_controls and bool(cam_cfg.width))
    return camera, cam_cfg


# --------------------------------------------------------------------------- actions
def _list(args: argparse.Namespace, env: _Env) -> int:
    from drivers import usb as usbmod
    from drivers.v4l2 import list_devices, query_node, stable_names

    print("V4L2 devices:")
    stable = stable_names()
    nodes = list_devices()
    for path in nodes:
        try:
            n = query_node(path)
            kind = "capture" if n.capture else "not a capture node (metadata?)"
            print(f"  {path:<14} {n.card} [{n.driver}, {n.bus_info}] {kind}")
        except CameraError as exc:
            print(f"  {path:<14} cannot open: {exc}")
        if path in stable:
            print(f"  {'':<14} stable name: {stable[path]}")
    if not nodes:
        print("  none")
    cfg = _config(args, required=False)
    print("Configured cameras:" + ("" if cfg else f" (no configuration at {args.config})"))
    for cam in cfg.cameras if cfg else []:
        print(f"  {cam.name:<14} {cam.driver:<7} {cam.address or '(simulated)'}  {cam.width}x{cam.height} @ {cam.fps:g} fps")
    if cfg and not cfg.cameras:
        print("  none")
    print("USB devices:")
    kwargs = {"sysfs_root": env.sysfs_root} if env.sysfs_root else {}
    try:
        devices = usbmod.enumerate_devices(backend=env.usb_backend, **kwargs)
    except HardwareUnavailable as exc:
        print(f"  cannot enumerate: {exc}")
        devices = []
    for d in devices:
        nodes_text = ", ".join(d.nodes) or "no /dev node found"
        fit = "1080p50 YUYV fits" if d.fits(1920, 1080, 50) else "1080p50 YUYV does not fit (use MJPEG or less)"
        extra = f"; {fit}" if d.kind in ("uvc", "u3v") else ""
        print(f"  {d.port_path:<8} {d.kind:<10} {d.usb_id} {d.product or '?'} serial={d.serial or '?'} "
              f"speed={d.speed} ({d.speed_mbps:g} Mbit/s) → {nodes_text}{extra}")
    if not devices:
        print("  none")
    return 0


def _probe(args: argparse.Namespace, env: _Env) -> int:
    camera, _ = _open(args, apply_controls=False)
    try:
        info = camera.info()
        print(f"{info.name}: {info.driver} {info.model}")
        print(f"  address: {info.address}")
        if info.serial:
            print(f"  serial/bus: {info.serial}")
        print(f"  current: {info.width}x{info.height} {info.pixel_format}"
              + (f", interlaced ({info.interlaced})" if info.interlaced else ", progressive"))
        formats = getattr(camera, "formats", None)
        if callable(formats):
            print("  formats:")
            for f in formats():
                sizes = ("from {}x{} to {}x{}".format(*f.sizes[0], *f.sizes[1]) if f.stepwise
                         else ", ".join(f"{w}x{h}" for w, h in f.sizes))
                print(f"    {f.fourcc:<5} {f.description}{' (compressed)' if f.compressed else ''}: {sizes}")
        rates = getattr(camera, "frame_rates", None)
        if callable(rates):
            print("  frame rates at current size: " + ", ".join(f"{r:g}" for r in rates()) + " fps")
        print("  controls:")
        for name in camera.controls.names():
            try:
                b = camera.controls.bounds(name)
                value = camera.controls.get(name)
            except CourtsideError as exc:
                print(f"    {name:<14} not available ({exc.message})")
                continue
            step = f" step {b.step:g}" if b.step else ""
            shown = format_shutter(value) if name == "exposure_us" else f"{value:g} {b.unit}"
            print(f"    {name:<14} {shown}  (range {b.minimum:g}..{b.maximum:g} {b.unit}{step})")
    finally:
        camera.close()
    return 0


def _set(args: argparse.Namespace, env: _Env) -> int:
    wanted: list[tuple[str, float]] = []
    if args.shutter:
        wanted.append(("exposure_us", parse_shutter_us(args.shutter)))
    if args.gain:
        wanted.append(("gain_db", parse_gain_db(args.gain)))
    if args.fps:
        wanted.append(("frame_rate_hz", parse_fps(args.fps)))
    if not wanted:
        raise UsageError("nothing to set", hint="give --shutter, --gain and/or --fps")
    camera, _ = _open(args, apply_controls=False)
    differs = False
    try:
        for name, value in wanted:
            applied = camera.controls.set(name, value)
            if name == "exposure_us":
                text = f"shutter: asked {format_shutter(value)} → applied {format_shutter(applied)}"
            elif name == "gain_db":
                text = f"gain: asked {value:g} dB → applied {applied:g} dB"
            else:
                text = f"frame rate: asked {value:g} fps → applied {applied:g} fps"
            if abs(applied - value) > 1e-6 * max(1.0, abs(value)):
                differs = True
                text += f"  (rounded by {applied - value:+g})"
            print(text)
    finally:
        camera.close()
    if differs:
        print("note: the camera rounds to its own steps; the applied values are the ones frames will carry")
    return 0


def _grab(args: argparse.Namespace, env: _Env) -> int:
    import cv2

    if args.count < 1:
        raise UsageError(f"-n {args.count}: need at least one frame")
    timeout_s = parse_duration_s(args.timeout)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    camera, _ = _open(args, apply_controls=True)
    records: list[dict[str, Any]] = []
    try:
        camera.start()
        for i in range(args.count):
            frame = camera.read(timeout_s=timeout_s)
            name = f"frame_{i:04d}.png"
            if not cv2.imwrite(str(out / name), frame.gray):
                raise HardwareUnavailable(f"cannot write {out / name}", hint="check the directory is writable")
            records.append({
                "index": i, "file": name, "seq": frame.seq, "t_ns": frame.t_ns, "exposure_us": frame.exposure_us,
                "gain_db": frame.gain_db, "pixel_format": frame.pixel_format, "width": frame.width,
                "height": frame.height, "field": frame.field, "meta": {k: v for k, v in frame.meta.items() if _jsonable(v)},
            })
        stats = camera.stats()
        info = camera.info()
    finally:
        camera.close()
    meta = {"camera": asdict(info), "stats": {k: v for k, v in asdict(stats).items() if _jsonable(v)}, "frames": records}
    (out / "frames.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    first, last = records[0], records[-1]
    span_s = (last["t_ns"] - first["t_ns"]) / 1e9
    print(f"{len(records)} frames from {info.name} ({info.width}x{info.height} {info.pixel_format}) → {out}/")
    print(f"  seq {first['seq']}..{last['seq']}, {span_s:.3f} s, dropped {stats.frames_dropped}, "
          f"shutter {format_shutter(last['exposure_us'])}, gain {last['gain_db']:g} dB")
    return 0


def _jsonable(value: Any) -> bool:
    try:
        json.dumps(value)
        return True
    except (TypeError, ValueError):
        return False
