"""Ball detector: motion proposals at low resolution, a small ONNX CNN on 3-frame crops, sub-pixel refinement.

A CNN on full 720p frames would cost far more than the ~2 ms per frame the trigger-to-verdict
budget allows, so the work is staged:
1. proposals: three-frame differencing at 1/4 resolution (paper 001's idea) — the moving blobs;
2. the project's own network (training/model.py) looks at a 3×48×48 stack (prev, cur, next) around
   each proposal and says where in it a ball centre is — motion and shape separate the ball from a
   white shoe or a line;
3. refine.refine_center turns each hit into a sub-pixel centre and a radius.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from importlib import resources
from typing import Sequence

import cv2
import numpy as np

from appliance.analysis.refine import refine_center
from appliance.errors import CourtsideError, UsageError
from appliance.log import log_event

log = logging.getLogger("courtside.analysis.detector")

CROP = 48  # network input side (training/model.py)
STRIDE = 4  # network output cell size
SCALE = 4  # proposal resolution divisor


class ModelError(CourtsideError):
    """The ONNX model cannot be loaded or does not have the expected shape."""


@dataclass
class Detection:
    frame: int
    u: float
    v: float
    radius_px: float
    score: float


@dataclass(frozen=True)
class DetectorParams:
    max_proposals: int = 16  # per frame, strongest motion first
    min_motion: float = 4.0  # grey levels of the blurred three-frame difference a proposal must exceed
    noise_factor: float = 2.0  # ... and this many times the frame's typical (median) difference
    proposal_nms_px: float = 20.0  # full-resolution distance between two proposals
    blur_px: int = 5  # box filter on the difference image: about a far ball's size (matched filter)
    score_threshold: float = 0.3  # candidate cells kept (the tracker weighs the rest)
    merge_px: float = 4.0  # hits closer than this in one frame are one ball
    min_snr: float = 2.0  # refinement: blob contrast over the local noise
    max_refine_shift_px: float = 1.5  # farther from the net's centre, the refinement caught something else
    # Centre of a detection: "net" (the network's cell offset, which has learnt that a lit ball is
    # brighter on top: 0.74 px RMSE on held-out begira scenes) or "refined" (the silhouette
    # centroid unless it strayed: 0.81 px there, pulled towards the light). The refinement always
    # gives the radius and vetoes hits the pixels do not support.
    centre: str = "net"
    batch: int = 256


def shipped_model_path() -> str:
    return str(resources.files("appliance.analysis").joinpath("models", "ball_detector.onnx"))


class BallDetector:
    def __init__(self, model_path: str | None = None, threads: int = 1, params: DetectorParams | None = None) -> None:
        import onnxruntime as ort  # heavy: imported only when a detector is made

        path = model_path or shipped_model_path()
        if not os.path.isfile(path):
            raise ModelError(
                f"ball detector model not found: {path}",
                hint="set [analysis] model to an .onnx file, or leave it empty for the shipped model (make model rebuilds it)",
            )
        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(threads))
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        try:
            self._session = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ModelError(f"cannot load ball detector model {path}: {exc}", hint="rebuild it with `make model`") from exc
        inp = self._session.get_inputs()[0]
        if list(inp.shape[1:]) != [3, CROP, CROP]:
            raise ModelError(f"model {path} takes {inp.shape}, expected (N, 3, {CROP}, {CROP})", hint="rebuild it with `make model`")
        self._input = inp.name
        self.model_path = path
        self.params = params or DetectorParams()

    # ------------------------------------------------------------------ public
    def detect(
        self, frames: Sequence[np.ndarray], roi: tuple[int, int, int, int] | None = None
    ) -> list[list[Detection]]:
        """All ball candidates of each frame, refined. `roi` = (x, y, width, height) in pixels.

        Frames are consecutive grey images (h, w) uint8; at least 3 are needed for motion.
        """
        gray = _check_frames(frames)
        h, w = gray[0].shape
        x0, y0, x1, y1 = _roi_bounds(roi, w, h)
        proposals = propose(gray, (x0, y0, x1, y1), self.params)
        crops, owners = _gather_crops(gray, proposals)
        hits = self._run_model(crops, owners)
        out: list[list[Detection]] = []
        for i in range(len(gray)):
            dets: list[Detection] = []
            for u, v, score in _merge(hits.get(i, []), self.params.merge_px):
                if not (x0 <= u < x1 and y0 <= v < y1):
                    continue
                r = refine_center(gray, i, u, v, min_snr=self.params.min_snr)
                if r is None:
                    continue  # the net saw a ball the pixels do not support
                if self.params.centre == "net" or (r.u - u) ** 2 + (r.v - v) ** 2 > self.params.max_refine_shift_px**2:
                    # The blob around the hit is not the ball alone (a shadow, a line, a limb
                    # touching it): the net's own centre is the better one; keep the radius.
                    dets.append(Detection(frame=i, u=u, v=v, radius_px=r.radius_px, score=score))
                else:
                    dets.append(Detection(frame=i, u=r.u, v=r.v, radius_px=r.radius_px, score=score))
            out.append(dets)
        log_event(
            log,
            "detect",
            level=logging.DEBUG,
            frames=len(gray),
            proposals=sum(len(p) for p in proposals),
            detections=sum(len(d) for d in out),
        )
        return out

    def propose(self, gray: Sequence[np.ndarray], bounds: tuple[int, int, int, int]) -> list[list[tuple[float, float]]]:
        return propose(gray, bounds, self.params)

    # ------------------------------------------------------------------ internals
    def _run_model(self, crops: np.ndarray, owners: list[tuple[int, int, int]]) -> dict[int, list[tuple[float, float, float]]]:
        """Hits (u, v, score) per frame from the heatmaps of all crops."""
        hits: dict[int, list[tuple[float, float, float]]] = {}
        if len(owners) == 0:
            return hits
        p = self.params
        maps = np.concatenate(
            [self._session.run(None, {self._input: crops[s : s + p.batch]})[0] for s in range(0, len(owners), p.batch)]
        )
        prob = 1.0 / (1.0 + np.exp(-maps[:, 0]))
        # Local maxima of each heatmap (3×3) above the threshold.
        padded = np.pad(prob, ((0, 0), (1, 1), (1, 1)), constant_values=0.0)
        gh, gw = prob.shape[1:]
        neigh = np.max(
            np.stack([padded[:, dy : dy + gh, dx : dx + gw] for dy in range(3) for dx in range(3)]), axis=0
        )
        cand = np.argwhere((prob >= neigh) & (prob >= p.score_threshold))
        for c, gy, gx in cand:
            frame, ox, oy = owners[c]
            u = ox + (gx + float(maps[c, 1, gy, gx])) * STRIDE - 0.5
            v = oy + (gy + float(maps[c, 2, gy, gx])) * STRIDE - 0.5
            hits.setdefault(frame, []).append((u, v, float(prob[c, gy, gx])))
        return hits


def propose(
    gray: Sequence[np.ndarray], bounds: tuple[int, int, int, int], params: DetectorParams | None = None
) -> list[list[tuple[float, float]]]:
    """Per frame, full-resolution centres of the strongest moving blobs inside bounds."""
    p = params or DetectorParams()
    x0, y0, x1, y1 = bounds
    n = len(gray)
    pool = np.ones((SCALE, SCALE), np.uint8)
    nms2 = (p.proposal_nms_px / SCALE) ** 2
    out: list[list[tuple[float, float]]] = []
    # |frame i − frame i+1| serves frames i and i+1: computed once (one full-res pass saved per frame)
    nxt_diff: np.ndarray | None = None
    prev_diff: np.ndarray | None = None
    for i in range(n):
        cur = gray[i]
        if i + 1 < n:
            nxt_diff = cv2.absdiff(cur, gray[i + 1])
            d_b = nxt_diff
        else:
            d_b = cv2.absdiff(cur, gray[max(i - 2, 0)])
        d_a = prev_diff if i > 0 and prev_diff is not None else (d_b if i + 1 < n else cv2.absdiff(cur, gray[min(i + 1, n - 1)]))
        prev_diff = nxt_diff
        # Moving in both directions: the ball's current footprint, not its ghosts. Differences at
        # full resolution (a 2 px ball vanishes in a 1/4 image), box-blurred against noise, then
        # max-pooled to 1/4 resolution where peaks are cheap to find.
        m = cv2.blur(cv2.min(d_a, d_b), (p.blur_px, p.blur_px))
        low = cv2.dilate(m, pool)[SCALE // 2 :: SCALE, SCALE // 2 :: SCALE].astype(np.float32)
        noise = float(np.median(low)) + 0.5
        # Centre-surround: a small isolated blob outranks the edge of a moving body.
        score = low - cv2.blur(low, (9, 9))
        thr = max(p.min_motion, p.noise_factor * noise)
        peaks = (low >= cv2.dilate(low, np.ones((3, 3), np.uint8))) & (low > thr)
        ys, xs = np.nonzero(peaks)
        order = np.argsort(-score[ys, xs])
        chosen: list[tuple[float, float]] = []
        for k in order:
            xf, yf = float(xs[k] * SCALE + SCALE // 2), float(ys[k] * SCALE + SCALE // 2)
            if not (x0 <= xf < x1 and y0 <= yf < y1):
                continue
            if any((xf - cx) ** 2 + (yf - cy) ** 2 < nms2 * SCALE * SCALE for cx, cy in chosen):
                continue
            chosen.append((xf, yf))
            if len(chosen) >= p.max_proposals:
                break
        out.append(chosen)
    return out


def _check_frames(frames: Sequence[np.ndarray]) -> list[np.ndarray]:
    if len(frames) == 0:
        raise UsageError("no frames to detect in", hint="pass the decoded frames of the clip")
    gray: list[np.ndarray] = []
    for f in frames:
        a = np.asarray(f)
        if a.ndim == 3 and a.shape[2] == 3:
            a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
        if a.ndim != 2:
            raise UsageError(f"frame of shape {a.shape} is not a grey image", hint="pass (h, w) uint8 luma planes")
        if a.dtype != np.uint8:
            a = np.clip(a, 0, 255).astype(np.uint8)
        gray.append(a)
    if any(g.shape != gray[0].shape for g in gray):
        raise UsageError("frames differ in size", hint="pass frames of one camera")
    return gray


def _roi_bounds(roi: tuple[int, int, int, int] | None, w: int, h: int) -> tuple[int, int, int, int]:
    if roi is None:
        return 0, 0, w, h
    x, y, rw, rh = (int(r) for r in roi)
    x0, y0, x1, y1 = max(0, x), max(0, y), min(w, x + rw), min(h, y + rh)
    if x1 <= x0 or y1 <= y0:
        raise UsageError(f"roi {roi} does not overlap the {w}x{h} frame", hint="give roi as (x, y, width, height) in pixels")
    return x0, y0, x1, y1


def crop_stack(gray: Sequence[np.ndarray], i: int, ox: int, oy: int) -> np.ndarray:
    """(3, CROP, CROP) float32 of frames i-1, i, i+1 with top-left (ox, oy); ends and edges replicated."""
    n = len(gray)
    h, w = gray[i].shape
    idx = (max(i - 1, 0), i, min(i + 1, n - 1))
    if 0 <= ox and ox + CROP <= w and 0 <= oy and oy + CROP <= h:  # fast path: plain slices
        return np.stack([gray[j][oy : oy + CROP, ox : ox + CROP] for j in idx]).astype(np.float32)
    xs = np.clip(np.arange(ox, ox + CROP), 0, w - 1)
    ys = np.clip(np.arange(oy, oy + CROP), 0, h - 1)
    return np.stack([gray[j][np.ix_(ys, xs)] for j in idx]).astype(np.float32)


def _gather_crops(gray: Sequence[np.ndarray], proposals: list[list[tuple[float, float]]]) -> tuple[np.ndarray, list[tuple[int, int, int]]]:
    owners: list[tuple[int, int, int]] = []
    stacks: list[np.ndarray] = []
    for i, props in enumerate(proposals):
        for u, v in props:
            ox, oy = int(round(u)) - CROP // 2, int(round(v)) - CROP // 2
            stacks.append(crop_stack(gray, i, ox, oy))
            owners.append((i, ox, oy))
    if not stacks:
        return np.zeros((0, 3, CROP, CROP), np.float32), owners
    return np.stack(stacks), owners


def _merge(hits: list[tuple[float, float, float]], merge_px: float) -> list[tuple[float, float, float]]:
    """Overlapping crops see one ball twice: keep the higher-scoring hit."""
    kept: list[tuple[float, float, float]] = []
    for u, v, s in sorted(hits, key=lambda t: -t[2]):
        if all((u - ku) ** 2 + (v - kv) ** 2 >= merge_px**2 for ku, kv, _ in kept):
            kept.append((u, v, s))
    return kept
