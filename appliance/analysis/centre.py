"""The ball's sub-pixel centre from a second, full-resolution look: the centre network.

The detector network says where a ball is to within a cell of 4 px and regresses the offset inside
it from quarter-resolution features; its centres are off by ~0.5 px RMS on frozen balls, mostly a
bias towards the lit side that changes with each scene's light. The centre network
(training/centre_model.py) sees a PATCH×PATCH cut of the previous, current and next frames at full
resolution, centred on the detector's rounded hit, and answers where in the cut the ball's centre
is (a soft arg-max over a per-pixel map, so the answer moves with the ball, not with the cut).
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from typing import Sequence, TypeVar

import numpy as np

from appliance.analysis.onnx_model import load_session

PATCH = 32  # full-resolution cut: a near ball (radius ~10 px) and the detector's reach around it


def shipped_centre_model_path() -> str:
    return str(resources.files("appliance.analysis").joinpath("models", "ball_centre.onnx"))


def patch_origin(u: float, v: float) -> tuple[int, int]:
    """Top-left pixel of the patch cut around a hit at (u, v): its rounded pixel in the middle (the
    training cuts its samples the same way)."""
    return int(round(u)) - PATCH // 2, int(round(v)) - PATCH // 2


def patch_stack(gray: Sequence[np.ndarray], i: int, ox: int, oy: int, size: int = PATCH) -> np.ndarray:
    """(3, size, size) uint8 of frames i-1, i, i+1 with top-left (ox, oy); ends and edges replicated."""
    n = len(gray)
    h, w = gray[i].shape
    idx = (max(i - 1, 0), i, min(i + 1, n - 1))
    if 0 <= ox and ox + size <= w and 0 <= oy and oy + size <= h:
        return np.stack([gray[j][oy : oy + size, ox : ox + size] for j in idx])
    xs = np.clip(np.arange(ox, ox + size), 0, w - 1)
    ys = np.clip(np.arange(oy, oy + size), 0, h - 1)
    return np.stack([gray[j][np.ix_(ys, xs)] for j in idx])


class CentreNet:
    """The centre network run with onnxruntime on the CPU."""

    def __init__(self, model_path: str | None = None, threads: int = 1) -> None:
        path = model_path or shipped_centre_model_path()
        self._session, self._input = load_session(path, threads, "ball centre", "centre_model", PATCH)
        self.model_path = path

    def centres(self, gray: Sequence[np.ndarray], hits: Sequence[tuple[int, float, float]]) -> np.ndarray:
        """(N, 2) full-resolution centres (u, v) for hits (frame, u, v) of the detector."""
        if not hits:
            return np.zeros((0, 2), float)
        origins = [patch_origin(u, v) for _, u, v in hits]
        x = np.stack([patch_stack(gray, i, ox, oy) for (i, _, _), (ox, oy) in zip(hits, origins)])
        out = self._session.run(None, {self._input: x.astype(np.float32)})[0]
        return np.asarray(origins, float) + np.asarray(out, float)


MAX_SHIFT_PX = 2.5  # farther from the detector's centre, the centre network looked at something else
P = TypeVar("P")


def look_again(frames: Sequence[np.ndarray], points: Sequence[P], net: CentreNet | None,
               max_shift_px: float = MAX_SHIFT_PX) -> list[P]:
    """The points (anything with frame, u, v: a track's points) with the centre network's centres,
    where they lie within max_shift_px of the detector's; the rest as they were. None: unchanged."""
    if net is None or not points:
        return list(points)
    got = net.centres(frames, [(int(p.frame), float(p.u), float(p.v)) for p in points])  # type: ignore[attr-defined]
    out: list[P] = []
    for p, (u, v) in zip(points, got):
        near = np.hypot(u - p.u, v - p.v) <= max_shift_px  # type: ignore[attr-defined]
        out.append(dataclasses.replace(p, u=float(u), v=float(v)) if near else p)  # type: ignore[type-var]
    return out
