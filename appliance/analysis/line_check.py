"""Is the line still where the calibration puts it? A camera knocked or sagging on its mount after
its calibration moves every call by the same millimetres, silently; this finds it on the frames
the box has anyway.

Along the line (every `step_mm` of it the camera sees), both painted edges are projected through
the calibration; across each edge, in the image, the brightness profile is sampled and the edge
found where the brightness climbs onto the paint the fastest (sub-pixel, from the parabola through
the derivative's peak). The signed distance from the projected edge to the found one, measured
towards OUT (court +y) and turned into millimetres on the court at that place, is how far the line
lies from its calibrated place. The median over the edges found is the answer: what one worn
stretch, a player or the ball on the line cannot move. A shift along the line is not seen, and
does not matter: the call is the distance across it.

Each profile is the median of the same samples in a few frames spread over a window, so that
players and the ball, which move, leave the static court behind.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from appliance.analysis.calibration import Calibration

SEARCH_PX = 10.0  # how far across an edge it is looked for: a knock beyond it is not measured, it is refused
STEP_PX = 0.25
MIN_EDGES = 8  # edges found, below which nothing is said
MIN_CONTRAST_SIGMAS = 6.0  # an edge's gradient over the profile's noise


@dataclass
class LineCheck:
    offset_mm: float | None  # median: the line as seen, from where the calibration puts it (+ = towards OUT)
    offset_px: float | None  # the same in image pixels (across the line)
    spread_mm: float | None  # the edges' scatter about it (1.4826 MAD)
    edges: int  # edges found
    tried: int  # edge places looked at

    def to_json(self) -> dict[str, float | int | None]:
        r = (lambda v: None if v is None else round(float(v), 2))
        return {"offset_mm": r(self.offset_mm), "offset_px": r(self.offset_px), "spread_mm": r(self.spread_mm),
                "edges": self.edges, "tried": self.tried}


def _visible_x(cal: Calibration, x_range_mm: tuple[float, float] | None, step_mm: float) -> np.ndarray:
    if x_range_mm is None:
        if cal.marks_court_mm is not None and len(cal.marks_court_mm):
            x_range_mm = (float(cal.marks_court_mm[:, 0].min()), float(cal.marks_court_mm[:, 0].max()))
        else:
            x_range_mm = (0.0, 12000.0)
    return np.arange(x_range_mm[0], x_range_mm[1] + step_mm / 2, step_mm)


def _edges(cal: Calibration, xs: np.ndarray, line_width_mm: float, w: int, h: int, s: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edge places inside the image: their sample points across the edge (E, S, 2), the paint's
    side (+1: towards OUT), and px per 10 mm across the line there."""
    maps, sides, scales = [], [], []
    for edge_y, paint_side in ((0.0, -1.0), (-line_width_mm, 1.0)):  # the paint lies at y < 0 of the outer edge
        pts = np.column_stack([xs, np.full_like(xs, edge_y), np.zeros_like(xs)])
        cam_z = (cal.R @ pts.T + cal.tvec.reshape(3, 1))[2]
        uv = cal.project(pts)
        t = cal.project(pts + [10.0, 0.0, 0.0]) - uv  # along the line
        n = np.column_stack([-t[:, 1], t[:, 0]])
        norm = np.linalg.norm(n, axis=1)
        ok = (cam_z > 0) & (norm > 1e-9)
        n = n / np.where(norm > 1e-9, norm, 1.0)[:, None]
        px_per_10mm = np.einsum("ij,ij->i", cal.project(pts + [0.0, 10.0, 0.0]) - uv, n)
        n = n * np.sign(px_per_10mm)[:, None]  # n points towards OUT in the image
        px_per_10mm = np.abs(px_per_10mm)
        line = uv[:, None, :] + s[None, :, None] * n[:, None, :]
        inside = (line[..., 0].min(1) >= 1) & (line[..., 0].max(1) <= w - 2) & (line[..., 1].min(1) >= 1) \
            & (line[..., 1].max(1) <= h - 2)
        keep = ok & inside & (px_per_10mm > 1e-6)
        maps.append(line[keep])
        sides.append(np.full(int(keep.sum()), paint_side))
        scales.append(px_per_10mm[keep])
    return np.concatenate(maps), np.concatenate(sides), np.concatenate(scales)


def check_line(cal: Calibration, frames: np.ndarray | Sequence[np.ndarray], line_width_mm: float,
               x_range_mm: tuple[float, float] | None = None, step_mm: float = 250.0, n_frames: int = 5) -> LineCheck:
    """How far the painted line lies from its calibrated place, in one gray image or in `n_frames`
    spread over a window of them (the per-sample median across them: players and the ball, which
    move, are gone); `x_range_mm`: the stretch of line looked at (default: the calibration marks' x)."""
    seq = [frames] if isinstance(frames, np.ndarray) and frames.ndim == 2 else list(frames)
    if not seq:
        raise ValueError("no frames")
    idx = np.unique(np.linspace(0, len(seq) - 1, min(n_frames, len(seq))).round().astype(int))
    h, w = np.asarray(seq[0]).shape[:2]
    s = np.arange(-SEARCH_PX, SEARCH_PX + STEP_PX / 2, STEP_PX)
    line, paint_side, px_per_10mm = _edges(cal, _visible_x(cal, x_range_mm, step_mm), line_width_mm, w, h, s)
    tried = len(line)
    if tried == 0:
        return LineCheck(None, None, None, 0, 0)
    mx, my = line[..., 0].astype(np.float32), line[..., 1].astype(np.float32)
    profiles = np.median(np.stack([cv2.remap(np.asarray(seq[i], np.float32), mx, my, cv2.INTER_LINEAR) for i in idx]),
                         axis=0)  # (E, S)
    # brightness rising onto the paint: towards -OUT at the outer edge, towards OUT at the inner one
    d = np.gradient(profiles, axis=1) * paint_side[:, None]
    k = np.argmax(d, axis=1)
    rows = np.arange(tried)
    dd = np.diff(profiles, axis=1)
    noise = 1.4826 * np.median(np.abs(dd - np.median(dd, axis=1, keepdims=True)), axis=1) + 1e-6
    good = (k > 0) & (k < len(s) - 1) & (d[rows, k] >= MIN_CONTRAST_SIGMAS * noise)
    kk = np.clip(k, 1, len(s) - 2)
    a, b, c = d[rows, kk - 1], d[rows, kk], d[rows, kk + 1]
    denom = a - 2 * b + c
    sub = np.where(denom < 0, 0.5 * (a - c) / np.where(denom < 0, denom, -1.0), 0.0)
    off_px = (s[kk] + sub * STEP_PX)[good]
    off_mm = off_px * 10.0 / px_per_10mm[good]
    if len(off_mm) < MIN_EDGES:
        return LineCheck(None, None, None, int(len(off_mm)), tried)
    med = float(np.median(off_mm))
    return LineCheck(med, float(np.median(off_px)), float(1.4826 * np.median(np.abs(off_mm - med))), int(len(off_mm)),
                     tried)
