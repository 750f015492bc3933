"""`courtside sim …`: the synthetic court world and simulated hardware.

    courtside sim render --preset begira --seed 3 --out /tmp/clip [--duration 3s]
    courtside sim still  --preset rally --seed 1 --t 2.0 --out frame.png

Heavy modules are imported inside the handlers so `courtside --help` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from appliance.errors import EXIT_OK, EXIT_USAGE


def _world_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="begira", choices=["begira", "rally"], help="which world (default begira)")
    p.add_argument("--seed", type=int, default=0, help="seed: picks camera, shot and distractors (default 0)")
    p.add_argument("--ball", default="pelota", choices=["pelota", "tennis", "tabletennis"])
    p.add_argument("--camera", default="a", choices=["a", "b"], help="viewpoint of the rally (default a)")
    p.add_argument("--resolution", default="720p", choices=["720p", "1080p"])
    p.add_argument("--fps", default=None, help="frame rate, e.g. 50 (default: the preset's)")
    p.add_argument("--exposure", default=None, help="shutter, e.g. 1/500 or 2000us (default: the preset's)")
    p.add_argument("--gain", default=None, help="gain, e.g. 6dB (default: the preset's)")
    p.add_argument("--board", action="store_true", help="lay a chessboard on the court (more calibration marks)")
    p.add_argument("--drag", action="store_true", help="quadratic air drag on the ball")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", metavar="SIMCOMMAND")
    r = sub.add_parser("render", help="render a clip (clip.ts), truth.json and marks.json",
                       description="Render the synthetic court to an H.264 MPEG-TS clip with its ground truth.")
    _world_args(r)
    r.add_argument("--out", required=True, help="output directory")
    r.add_argument("--duration", default="3s", help="clip length (default 3s)")
    r.add_argument("--crf", type=int, default=18, help="x264 quality (default 18)")
    r.add_argument("--marks-noise-px", type=float, default=0.0, help="pixel noise on the calibration marks")
    r.set_defaults(func=_run_render)
    s = sub.add_parser("still", help="write one frame as PNG", description="Render one frame of the world to a PNG.")
    _world_args(s)
    s.add_argument("--t", default="1.46s", help="world time of the frame (default 1.46s, just before begira's bounce)")
    s.add_argument("--out", required=True, help="PNG file to write")
    s.set_defaults(func=_run_still)


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from appliance.units import parse_fps, parse_gain_db, parse_shutter_us

    o: dict[str, Any] = {"ball": args.ball, "camera": args.camera, "resolution": args.resolution,
                         "board": args.board, "drag": args.drag}
    if args.fps:
        o["fps"] = parse_fps(args.fps)
    if args.exposure:
        o["exposure_us"] = parse_shutter_us(args.exposure)
    if args.gain:
        o["gain_db"] = parse_gain_db(args.gain)
    return o


def _run_render(args: argparse.Namespace) -> int:
    from appliance.units import format_shutter, parse_duration_s
    from hw_mocks.presets import make_world
    from hw_mocks.render import render_clip

    duration_s = parse_duration_s(args.duration)
    extra = {"t_contact_s": duration_s / 2} if args.preset == "begira" else {}  # the bounce mid-clip
    world = make_world(args.preset, args.seed, **_overrides(args), **extra)
    clip = render_clip(world, args.out, duration_s, crf=args.crf, marks_noise_px=args.marks_noise_px)
    cfg = world.config
    print(f"clip:   {clip.clip}")
    print(f"truth:  {clip.truth}")
    print(f"marks:  {clip.marks}")
    print(f"world:  preset={cfg.preset} seed={cfg.seed} {world.camera.width}x{world.camera.height} "
          f"{clip.fps:g} fps, shutter {format_shutter(cfg.exposure_us)}, gain {cfg.gain_db:g} dB, "
          f"{clip.n_frames} frames, ball {cfg.ball.diameter_mm:g} mm")
    if not clip.bounces:
        print("bounce: none in this clip")
    for i, b in enumerate(clip.bounces):
        verdict = "OUT" if b.distance_to_line_mm > 0 else "IN"
        print(f"bounce {i + 1}: t={b.t_ns / 1e9:.6f} s at x={b.x_mm:.1f} mm y={b.y_mm:.1f} mm, "
              f"distance to line {b.distance_to_line_mm:+.1f} mm ({verdict})")
    return EXIT_OK


def _run_still(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from appliance.errors import CourtsideError
    from appliance.units import parse_duration_s
    from hw_mocks.presets import make_world

    world = make_world(args.preset, args.seed, **_overrides(args))
    t_ns = int(round(parse_duration_s(args.t) * 1e9))
    img = world.render(t_ns, rng=np.random.default_rng(args.seed))
    out = Path(args.out)
    if not cv2.imwrite(str(out), img):
        raise CourtsideError(f"cannot write {out}", hint="give a writable path ending in .png")
    tr = world.frame_truth(t_ns)
    where = f"ball at {tr.center_px[0]:.2f},{tr.center_px[1]:.2f} px" if tr.visible and tr.center_px else "ball not visible"
    print(f"{out}: t={t_ns / 1e9:.3f} s, {where}")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    func = getattr(args, "func", None)
    if func is None or getattr(args, "sim_command", None) is None:
        print("courtside sim: choose a subcommand: render, still (see courtside sim --help)")
        return EXIT_USAGE
    return int(func(args))
