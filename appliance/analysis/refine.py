"""Sub-pixel ball centre and radius from one frame and its temporal background.

The background is the median of neighbouring frames (the ball has moved on, the court has not).
The centre is the centroid of the background-subtracted signal (in the ball's polarity) over the
blob around the seed: for a ball blurred at constant velocity that centroid is the mid-exposure
position, which is what the frame timestamp means. The radius comes from the blob's second moments:
across the motion the intensity profile of a disc swept along a line is still the disc's chord
profile, whose variance is r²/4, so r = 2·sqrt(λ_min) holds blurred or not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

BACKGROUND_OFFSETS = (-4, -2, 2, 4)  # far enough that a moving ball has left its own footprint


@dataclass(frozen=True)
class Refined:
    u: float
    v: float
    radius_px: float
    contrast: float  # peak background-subtracted signal, grey levels
    snr: float  # contrast over the local noise
    u_bright: float = 0.0  # contrast-weighted centroid: pulled towards the lit side of the ball
    v_bright: float = 0.0


def background_indices(index: int, n_frames: int, offsets: Sequence[int] = BACKGROUND_OFFSETS) -> list[int]:
    """Neighbour frames for the temporal median; near the ends the missing side is mirrored."""
    out: list[int] = []
    for off in offsets:
        j = index + off
        if not 0 <= j < n_frames:
            j = index - off
        if 0 <= j < n_frames and j != index and j not in out:
            out.append(j)
    return out


def _patch(img: np.ndarray, x0: int, y0: int, size: int) -> np.ndarray:
    """size×size float32 patch with top-left (x0, y0), edges replicated outside the image."""
    h, w = img.shape[:2]
    xs = np.clip(np.arange(x0, x0 + size), 0, w - 1)
    ys = np.clip(np.arange(y0, y0 + size), 0, h - 1)
    return img[np.ix_(ys, xs)].astype(np.float32)


def refine_center(
    frames: Sequence[np.ndarray],
    index: int,
    u0: float,
    v0: float,
    half_size: int = 16,
    min_snr: float = 4.0,
) -> Refined | None:
    """Refine a seed (u0, v0) in frames[index]; None when no blob stands out of the background."""
    size = 2 * half_size + 1
    x0 = int(round(u0)) - half_size
    y0 = int(round(v0)) - half_size
    cur = _patch(frames[index], x0, y0, size)
    nb = background_indices(index, len(frames))
    if not nb:
        return None
    bg = np.median(np.stack([_patch(frames[j], x0, y0, size) for j in nb]), axis=0)
    diff = cur - bg
    # Noise from the median absolute deviation: robust to the ball occupying part of the patch.
    noise = max(1.4826 * float(np.median(np.abs(diff - np.median(diff)))), 0.5)
    smooth = cv2.GaussianBlur(diff, (5, 5), 1.0)
    c = half_size
    core = smooth[c - 4 : c + 5, c - 4 : c + 5]
    iy, ix = np.unravel_index(int(np.argmax(np.abs(core))), core.shape)
    sign = 1.0 if core[iy, ix] >= 0 else -1.0  # a ball may be darker than the court
    sig = sign * diff
    peak = float(sign * smooth[c - 4 + iy, c - 4 + ix])
    if peak < min_snr * noise:
        return None
    # The blob: pixels above a threshold connected to the peak, grown by 2 px to keep the soft rim.
    thr = max(0.3 * peak, 2.5 * noise)
    mask = (sign * smooth > thr).astype(np.uint8)
    n, labels = cv2.connectedComponents(mask, connectivity=8)
    lab = labels[c - 4 + iy, c - 4 + ix]
    if lab == 0:
        return None
    blob = (labels == lab).astype(np.uint8)
    blob = cv2.dilate(blob, np.ones((5, 5), np.uint8))
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    # Centre from the silhouette, not the brightness: a lit ball is brighter on top, and on a
    # textured court the contrast varies across it. Each pixel's signal over the strongest signal
    # next to it (3×3 max) is ≈ its coverage: ≈1 inside whatever the shading, a ramp at the rim.
    pos = np.where(blob > 0, np.maximum(sig, 0.0), 0.0).astype(np.float32)
    level = float(np.percentile(pos[blob > 0], 90))
    # The floor keeps noise around the ball from counting as covered.
    local = np.maximum(cv2.dilate(pos, np.ones((3, 3), np.uint8)), max(0.35 * level, 3.0 * noise))
    cover = np.minimum(pos / local, 1.0)
    total = float(cover.sum())
    if total <= 0:
        return None
    cx = float((cover * xs).sum() / total)
    cy = float((cover * ys).sum() / total)
    # Radius from the second moments of the coverage weighted by contrast over the ball's level
    # (the chord profile across the motion has variance r²/4, blurred or not).
    core_px = (sign * cur)[blob > 0]
    ball_level = sign * float(np.percentile(core_px, 90))
    span = sign * (ball_level - bg)
    wr = np.where(span > 3.0 * noise, sig / np.maximum(span, 1e-6), sig / max(peak, 1e-6))
    w = np.where(blob > 0, np.clip(wr, 0.0, 1.5), 0.0)
    tw = float(w.sum())
    if tw <= 0:
        return None
    mx = float((w * xs).sum() / tw)
    my = float((w * ys).sum() / tw)
    dx, dy = xs - mx, ys - my
    cxx = float((w * dx * dx).sum() / tw)
    cyy = float((w * dy * dy).sum() / tw)
    cxy = float((w * dx * dy).sum() / tw)
    lam_min = 0.5 * (cxx + cyy) - math.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
    radius = 2.0 * math.sqrt(max(lam_min, 0.0))
    return Refined(u=x0 + cx, v=y0 + cy, radius_px=radius, contrast=peak, snr=peak / noise,
                   u_bright=x0 + mx, v_bright=y0 + my)
