"""`courtside measure CLIP.ts --calibration calib.json`: the last bounce in a clip, IN or OUT.

Exit 0 with a verdict (NO_BOUNCE included, with its reason); typed errors (corrupt clip,
calibration for another image size, …) exit non-zero with a hint, never a traceback.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from appliance.errors import EXIT_OK


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("clip", help="a TS clip (courtside clip cuts one from the recording)")
    parser.add_argument("--calibration", required=True, help="calibration JSON from courtside calibrate")
    parser.add_argument("--config", dest="measure_config", help="configuration file for court and analysis settings")
    parser.add_argument("--ball-diameter-mm", type=float)
    parser.add_argument("--line-width-mm", type=float)
    parser.add_argument("--contact-radius-mm", type=float)
    parser.add_argument("--line-touch", choices=("in", "out"))
    parser.add_argument("--method", choices=("ballistic", "begira2d"))
    parser.add_argument("--model", help="ONNX ball detector (default: the shipped one)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--report", help="write the report PNG here")


def _config(args: argparse.Namespace):  # -> Config | None
    from appliance.config import load_config

    path = args.measure_config
    if path:
        return load_config(path)
    root = getattr(args, "config", None)
    if root and Path(root).exists():
        return load_config(root)
    return None


def run(args: argparse.Namespace) -> int:
    from appliance.analysis.calibration import load_calibration
    from appliance.analysis.measure import CourtGeometry, measure_clip

    cfg = _config(args)
    court = CourtGeometry.from_config(
        cfg.court if cfg else None,
        ball_diameter_mm=args.ball_diameter_mm,
        line_width_mm=args.line_width_mm,
        contact_radius_mm=args.contact_radius_mm,
        line_touch=args.line_touch,
    )
    method = args.method or (cfg.analysis.method if cfg else "ballistic")
    model = args.model or (cfg.analysis.model if cfg else None) or None
    threads = cfg.analysis.threads if cfg else 1
    cal = load_calibration(args.calibration)
    m, frames = measure_clip(args.clip, cal, court, method=method, model_path=model, threads=threads)
    if args.report:
        from appliance.outputs.report import render_report

        render_report(m, frames, cal, court.line_width_mm, court.contact_radius_mm, court.ball_diameter_mm, args.report)
    if args.json:
        print(json.dumps(m.to_json()))
        return EXIT_OK
    if m.bounce is None:
        print(f"NO_BOUNCE: {m.reason}")
        return EXIT_OK
    b = m.bounce
    side = "outside" if b.distance_to_line_mm > 0 else "inside"
    print(f"{m.verdict}: contact {abs(b.distance_to_line_mm):.1f} mm {side} the line's outer edge "
          f"(95 %: {b.ci95_mm[0]:+.1f} .. {b.ci95_mm[1]:+.1f} mm), x={b.x_mm:.0f} mm, frame {b.frame}, {b.method}")
    for other in m.bounces[:-1]:
        print(f"  earlier bounce: frame {other.frame}, x={other.x_mm:.0f} mm, {other.distance_to_line_mm:+.1f} mm")
    print("  timings: " + ", ".join(f"{k} {v:.0f} ms" for k, v in m.timings_ms.items()))
    return EXIT_OK
