"""The report picture: a top view of the court around the bounce beside the camera frame nearest
the bounce with the ball's track drawn on it."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

_GREEN, _RED, _YELLOW, _WHITE, _GREY = (60, 200, 60), (40, 40, 230), (0, 220, 255), (255, 255, 255), (150, 150, 150)


def _top_view(m: Any, line_width_mm: float, contact_radius_mm: float, ball_radius_mm: float, size: int) -> np.ndarray:
    """Court around the contact, scaled so the line, the ball and the interval are all readable."""
    img = np.full((size, size, 3), (70, 110, 60), np.uint8)  # court green
    b = m.bounce
    span = max(4 * ball_radius_mm, 3 * line_width_mm, 2.5 * abs(b.y_mm) + 2 * ball_radius_mm, 2.5 * (b.ci95_mm[1] - b.ci95_mm[0]))
    s = size / span  # px per mm
    cx, cy = b.x_mm, 0.5 * b.y_mm - 0.5 * line_width_mm

    def to_px(x: float, y: float) -> tuple[int, int]:
        # x along the line → image right; y towards OUT → image up
        return int(round(size / 2 + (x - cx) * s)), int(round(size / 2 - (y - cy) * s))

    x0, x1 = cx - span, cx + span
    cv2.rectangle(img, to_px(x0, 0.0), to_px(x1, -line_width_mm), _WHITE, -1)
    cv2.putText(img, "OUT", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, _WHITE, 1, cv2.LINE_AA)
    cv2.putText(img, "IN", (8, size - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, _WHITE, 1, cv2.LINE_AA)
    c = to_px(b.x_mm, b.y_mm)
    cv2.circle(img, c, max(2, int(round(ball_radius_mm * s))), _GREY, 1, cv2.LINE_AA)
    cv2.circle(img, c, max(2, int(round(contact_radius_mm * s))), _YELLOW if m.verdict == "TOO_CLOSE_TO_CALL" else (_RED if m.verdict == "OUT" else _GREEN), -1, cv2.LINE_AA)
    # The 95 % interval of the distance, as a bar across the line.
    lo, hi = to_px(b.x_mm, b.ci95_mm[0]), to_px(b.x_mm, b.ci95_mm[1])
    xb = c[0] + max(12, int(ball_radius_mm * s) + 8)
    cv2.line(img, (xb, lo[1]), (xb, hi[1]), _YELLOW, 2)
    for yy in (lo[1], hi[1]):
        cv2.line(img, (xb - 5, yy), (xb + 5, yy), _YELLOW, 2)
    cv2.circle(img, c, 2, (0, 0, 0), -1)
    return img


def render_report(
    measurement: Any,
    frames: Sequence[np.ndarray],
    calibration: Any,
    line_width_mm: float,
    contact_radius_mm: float,
    ball_diameter_mm: float,
    out_path: str | Path | None = None,
    frame_numbers: Sequence[int] | None = None,
) -> np.ndarray:
    """BGR report image (written to out_path when given)."""
    m = measurement
    h = 540
    cam_img: np.ndarray
    if frames:
        idx = 0
        if m.bounce is not None:
            idx = m.bounce.frame
            if frame_numbers is not None:
                idx = int(np.argmin(np.abs(np.asarray(frame_numbers) - m.bounce.frame)))
        idx = int(np.clip(idx, 0, len(frames) - 1))
        f = frames[idx]
        cam_img = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) if f.ndim == 2 else f.copy()
        if m.track_uv is not None and len(m.track_uv) >= 2:
            pts = np.round(np.asarray(m.track_uv) * 16).astype(np.int32)
            cv2.polylines(cam_img, [pts], False, _YELLOW, 1, cv2.LINE_AA, shift=4)
            for p in m.track_uv:
                cv2.circle(cam_img, (int(round(p[0])), int(round(p[1]))), 2, _YELLOW, -1)
        if m.bounce is not None and calibration is not None:
            uv = calibration.project(np.array([[m.bounce.x_mm, m.bounce.y_mm, 0.0]]))[0]
            cv2.drawMarker(cam_img, (int(round(uv[0])), int(round(uv[1]))), _RED, cv2.MARKER_CROSS, 18, 2)
        scale = h / cam_img.shape[0]
        cam_img = cv2.resize(cam_img, (max(1, int(round(cam_img.shape[1] * scale))), h), interpolation=cv2.INTER_AREA)
    else:
        cam_img = np.zeros((h, int(h * 16 / 9), 3), np.uint8)
    if m.bounce is not None:
        top = _top_view(m, line_width_mm, contact_radius_mm, ball_diameter_mm / 2.0, h)
    else:
        top = np.zeros((h, h, 3), np.uint8)
    img = np.hstack([top, cam_img])
    banner = np.zeros((60, img.shape[1], 3), np.uint8)
    if m.bounce is not None:
        b = m.bounce
        text = f"{m.verdict}   {b.distance_to_line_mm:+.1f} mm from the line   95%: {b.ci95_mm[0]:+.1f} .. {b.ci95_mm[1]:+.1f} mm   ({b.method})"
    else:
        text = f"{m.verdict}: {m.reason}"
    color = {"IN": _GREEN, "OUT": _RED}.get(m.verdict, _YELLOW)
    cv2.putText(banner, text, (12, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.9, color, 2, cv2.LINE_AA)
    img = np.vstack([banner, img])
    if out_path is not None:
        if not cv2.imwrite(str(out_path), img):
            from appliance.errors import CourtsideError

            raise CourtsideError(f"cannot write the report to {out_path}", hint="check the directory exists and is writable")
    return img
