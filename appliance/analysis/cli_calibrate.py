"""`courtside calibrate`: court pose from marks, intrinsics from a board, and an overlay check.

    courtside calibrate --marks marks.json --out calib.json [--intrinsics intr.json] [--image-size 1280x720]
    courtside calibrate intrinsics --board chessboard:9x6:25mm IMG… --out intr.json
    courtside calibrate check --calibration calib.json IMAGE --out overlay.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from appliance.errors import EXIT_OK, UsageError


def image_size_arg(text: str) -> tuple[int, int]:
    """An image size written WIDTHxHEIGHT (`1280x720`), as an argparse type."""
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"write the size as WIDTHxHEIGHT, e.g. 1280x720, not {text!r}") from exc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--marks", help="marks JSON clicked on a camera image")
    parser.add_argument("--out", help="calibration JSON to write")
    parser.add_argument("--intrinsics", help="intrinsics JSON from `calibrate intrinsics` (else those in the marks file, else estimated)")
    parser.add_argument("--image-size", type=image_size_arg, help="the camera's recording size WxH (refuses marks of another size)")
    parser.add_argument("--max-rms-px", type=float, default=2.0, help="refuse a calibration above this reprojection error (default 2)")
    parser.add_argument("--refine", default="auto", help="intrinsics refined on the marks: auto, none, or a list like f,k1 (f, c, k1, k2)")
    sub = parser.add_subparsers(dest="calib_action", metavar="ACTION")
    p = sub.add_parser("intrinsics", help="K and distortion from board images")
    p.add_argument("--board", required=True, help="chessboard:9x6:25mm (inner corners) or charuco:7x5:30mm:22mm")
    p.add_argument("images", nargs="+", help="board images")
    p.add_argument("--out", dest="intr_out", required=True, help="intrinsics JSON to write")
    c = sub.add_parser("check", help="draw the calibrated court over a camera image")
    c.add_argument("--calibration", required=True)
    c.add_argument("image", help="a camera image (PNG/JPEG) at the calibrated size")
    c.add_argument("--out", dest="check_out", required=True, help="overlay PNG to write")
    c.add_argument("--line-width-mm", type=float, default=50.0)


def _read_image(path: str) -> np.ndarray:
    import cv2

    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UsageError(f"cannot read image {path}", hint="give a PNG or JPEG file")
    return img


def run(args: argparse.Namespace) -> int:
    from appliance.analysis import calibration as cb

    action = getattr(args, "calib_action", None)
    if action == "intrinsics":
        board = cb.parse_board(args.board)
        intr = cb.calibrate_intrinsics([_read_image(p) for p in args.images], board)
        Path(args.intr_out).write_text(json.dumps({
            "image_size": list(intr.image_size), "K": intr.K.tolist(), "dist": intr.dist.tolist(),
            "rms_px": intr.rms_px, "views": intr.views_used,
        }, indent=1) + "\n")
        print(f"intrinsics from {intr.views_used} views: f={intr.K[0, 0]:.1f} px, RMS {intr.rms_px:.3f} px -> {args.intr_out}")
        return EXIT_OK
    if action == "check":
        import cv2

        cal = cb.load_calibration(args.calibration)
        img = _read_image(args.image)
        cal.check_image_size(img.shape[1], img.shape[0])
        cv2.imwrite(args.check_out, cb.draw_overlay(cal, img, args.line_width_mm))
        print(f"overlay -> {args.check_out} (RMS {cal.rms_px:.2f} px = {cal.rms_mm:.1f} mm on the court)")
        from appliance.analysis.line_check import check_line

        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        lc = check_line(cal, gray, args.line_width_mm)
        if lc.offset_mm is None:
            print(f"the painted line: not found well enough ({lc.edges} of {lc.tried} edge places); look at the overlay")
        else:  # the bias every call of this camera would carry
            print(f"the painted line: {lc.offset_mm:+.1f} mm from where the calibration puts it (+ = towards OUT; "
                  f"{lc.edges} edges, spread {lc.spread_mm:.1f} mm)")
        return EXIT_OK
    if not args.marks or not args.out:
        raise UsageError("calibrate needs --marks and --out (or an action: intrinsics, check)",
                         hint="courtside calibrate --marks marks.json --out calib.json")
    marks = cb.load_marks(args.marks)
    K = dist = None
    if args.intrinsics:
        try:
            data = json.loads(Path(args.intrinsics).read_text())
            K, dist = np.array(data["K"], float), np.array(data["dist"], float)
        except (OSError, ValueError, KeyError) as exc:
            raise UsageError(f"cannot read intrinsics {args.intrinsics}: {exc}", hint="write it with courtside calibrate intrinsics") from exc
    refine = None if args.refine == "auto" else () if args.refine == "none" else tuple(s.strip() for s in args.refine.split(","))
    bad = [r for r in refine or () if r not in cb.REFINABLE]
    if bad:
        raise UsageError(f"cannot refine {', '.join(bad)}", hint=f"choose among {', '.join(cb.REFINABLE)}")
    cal = cb.calibrate_from_marks(marks, K, dist, refine, args.max_rms_px, args.image_size)
    cal.save(args.out)
    c = cal.camera_center_mm
    print(f"calibrated from {len(marks.court_mm)} marks: RMS {cal.rms_px:.2f} px = {cal.rms_mm:.1f} mm on the court; "
          f"camera at ({c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f}) mm, f={cal.K[0, 0]:.1f} px; refined {','.join(cal.refined) or 'pose only'} -> {args.out}")
    return EXIT_OK
