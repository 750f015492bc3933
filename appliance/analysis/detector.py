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
from dataclasses import dataclass
from importlib import resources
from typing import Sequence

import cv2
import numpy as np

from appliance.analysis.centre import CentreNet, patch_stack
from appliance.analysis.onnx_model import ModelError, load_session  # noqa: F401  (ModelError: callers catch it from here)
from appliance.analysis.refine import refine_center
from appliance.errors import UsageError
from appliance.log import log_event

log = logging.getLogger("courtside.analysis.detector")

CROP = 48  # network input side (training/model.py)
STRIDE = 4  # network output cell size
SCALE = 4  # proposal resolution divisor
CENTRES = ("net", "refined")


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
    # gives the radius and vetoes hits the pixels do not support. The tracked ball's centres get a
    # second look at full resolution afterwards (BallDetector.centre_net, appliance/analysis/centre.py).
    centre: str = "net"
    batch: int = 256


def shipped_model_path() -> str:
    return str(resources.files("appliance.analysis").joinpath("models", "ball_detector.onnx"))


class BallDetector:
    def __init__(self, model_path: str | None = None, threads: int = 1, params: DetectorParams | None = None,
                 centre_model_path: str | None = None, second_look: bool = True) -> None:
        """`centre_model_path`: the centre network (None: the shipped one), loaded unless
        `second_look` is False (then `centre_net` is None and the track keeps the detector's centres)."""
        path = model_path or shipped_model_path()
        self._session, self._input = load_session(path, threads, "ball detector", "model", CROP)
        self.model_path = path
        self.params = params or DetectorParams()
        if self.params.centre not in CENTRES:
            raise UsageError(f"detector centre {self.params.centre!r} is not one of {', '.join(CENTRES)}",
                             hint="use net or refined")
        self.centre_net: CentreNet | None = None
        if second_look:
            self.centre_net = CentreNet(centre_model_path, threads=threads)

    # ------------------------------------------------------------------ public
    def detect(
        self, frames: Sequence[np.ndarray], roi: tuple[int, int, int, int] | None = None
    ) -> list[list[Detection]]:
        """All ball candidates of each frame, refined. `roi` = (x, y, width, height) in pixels.

        Frames are consecutive grey images (h, w) uint8; at least 3 are needed for motion.
        """
        stream = self.stream(roi)
        for f in frames:
            stream.push(f)  # each frame checked there
        return stream.finish()

    def stream(self, roi: tuple[int, int, int, int] | None = None) -> "DetectionStream":
        """detect() a frame at a time, for frames still being decoded (DetectionStream)."""
        return DetectionStream(self, roi)

    def propose(self, gray: Sequence[np.ndarray], bounds: tuple[int, int, int, int]) -> list[list[tuple[float, float]]]:
        return propose(gray, bounds, self.params)

    # ------------------------------------------------------------------ internals
    def _run_model(self, crops: np.ndarray, owners: list[tuple[int, int, int]]) -> dict[int, list[tuple[float, float, float]]]:
        """Hits (u, v, score) per frame from the heatmaps of all crops."""
        hits: dict[int, list[tuple[float, float, float]]] = {}
        for s in range(0, len(owners), self.params.batch):
            self._batch_hits(crops[s : s + self.params.batch], owners[s : s + self.params.batch], hits)
        return hits

    def _batch_hits(self, crops: np.ndarray, owners: Sequence[tuple[int, int, int]],
                    hits: dict[int, list[tuple[float, float, float]]]) -> None:
        """The network on one batch of crops; its hits appended to `hits` (per frame, crop order)."""
        if len(owners) == 0:
            return
        maps = self._session.run(None, {self._input: crops})[0]
        prob = 1.0 / (1.0 + np.exp(-maps[:, 0]))
        # Local maxima of each heatmap (3×3) above the threshold.
        padded = np.pad(prob, ((0, 0), (1, 1), (1, 1)), constant_values=0.0)
        gh, gw = prob.shape[1:]
        neigh = np.max(
            np.stack([padded[:, dy : dy + gh, dx : dx + gw] for dy in range(3) for dx in range(3)]), axis=0
        )
        cand = np.argwhere((prob >= neigh) & (prob >= self.params.score_threshold))
        for c, gy, gx in cand:
            frame, ox, oy = owners[c]
            u = ox + (gx + float(maps[c, 1, gy, gx])) * STRIDE - 0.5
            v = oy + (gy + float(maps[c, 2, gy, gx])) * STRIDE - 0.5
            hits.setdefault(frame, []).append((u, v, float(prob[c, gy, gx])))


class DetectionStream:
    """BallDetector.detect() fed one frame at a time: proposals and crops of frame i as soon as
    frame i+1 is in, the network on every full batch of crops, the sub-pixel refinement (which
    looks at frames on both sides, mirrored at the window's end) once the window is complete. The
    batches are the ones a whole-window detect() makes, so the result is the same; the work is done
    while the decoder, on the other core, produces the next frames."""

    def __init__(self, detector: BallDetector, roi: tuple[int, int, int, int] | None = None) -> None:
        self._det = detector
        self._roi = roi
        self.gray: list[np.ndarray] = []
        self._bounds: tuple[int, int, int, int] = (0, 0, 0, 0)
        self._proposer: _Proposer | None = None
        self._crops: list[np.ndarray] = []
        self._owners: list[tuple[int, int, int]] = []
        self._hits: dict[int, list[tuple[float, float, float]]] = {}
        self._proposals = 0

    def push(self, frame: np.ndarray) -> None:
        g = _gray(frame)
        if self.gray and g.shape != self.gray[0].shape:
            raise UsageError("frames differ in size", hint="pass frames of one camera")
        self.gray.append(g)
        if self._proposer is None:
            h, w = g.shape
            self._bounds = _roi_bounds(self._roi, w, h)
            self._proposer = _Proposer(self._bounds, self._det.params)
        if len(self.gray) >= 2:
            i = len(self.gray) - 2
            self._take(i, self._proposer.frame(self.gray, i, last=False))

    def _take(self, i: int, props: list[tuple[float, float]]) -> None:
        self._proposals += len(props)
        for u, v in props:
            ox, oy = int(round(u)) - CROP // 2, int(round(v)) - CROP // 2
            self._crops.append(crop_stack(self.gray, i, ox, oy))
            self._owners.append((i, ox, oy))
        batch = self._det.params.batch
        while len(self._crops) >= batch:
            self._det._batch_hits(np.stack(self._crops[:batch]), self._owners[:batch], self._hits)
            del self._crops[:batch], self._owners[:batch]

    def finish(self) -> list[list[Detection]]:
        """The detections of every frame pushed (the window ends here)."""
        if not self.gray or self._proposer is None:
            raise UsageError("no frames to detect in", hint="pass the decoded frames of the clip")
        gray, p = self.gray, self._det.params
        self._take(len(gray) - 1, self._proposer.frame(gray, len(gray) - 1, last=True))
        if self._crops:
            self._det._batch_hits(np.stack(self._crops), self._owners, self._hits)
            self._crops, self._owners = [], []
        x0, y0, x1, y1 = self._bounds
        out: list[list[Detection]] = []
        for i in range(len(gray)):
            dets: list[Detection] = []
            for u, v, score in _merge(self._hits.get(i, []), p.merge_px):
                if not (x0 <= u < x1 and y0 <= v < y1):
                    continue
                r = refine_center(gray, i, u, v, min_snr=p.min_snr)
                if r is None:
                    continue  # the net saw a ball the pixels do not support
                if p.centre == "net" or (r.u - u) ** 2 + (r.v - v) ** 2 > p.max_refine_shift_px**2:
                    # The blob around the hit is not the ball alone (a shadow, a line, a limb
                    # touching it): the net's own centre is the better one; keep the radius.
                    dets.append(Detection(frame=i, u=u, v=v, radius_px=r.radius_px, score=score))
                else:
                    dets.append(Detection(frame=i, u=r.u, v=r.v, radius_px=r.radius_px, score=score))
            out.append(dets)
        log_event(log, "detect", level=logging.DEBUG, frames=len(gray), proposals=self._proposals,
                  detections=sum(len(d) for d in out))
        return out


def propose(
    gray: Sequence[np.ndarray], bounds: tuple[int, int, int, int], params: DetectorParams | None = None
) -> list[list[tuple[float, float]]]:
    """Per frame, full-resolution centres of the strongest moving blobs inside bounds."""
    pr = _Proposer(bounds, params or DetectorParams())
    n = len(gray)
    return [pr.frame(gray, i, last=i == n - 1) for i in range(n)]


class _Proposer:
    """propose() a frame at a time: frame i needs frames i−1, i and i+1 (the last frame: i−2)."""

    def __init__(self, bounds: tuple[int, int, int, int], params: DetectorParams) -> None:
        self.bounds, self.p = bounds, params
        self._pool = np.ones((SCALE, SCALE), np.uint8)
        # |frame i − frame i+1| serves frames i and i+1: computed once (one full-res pass saved per frame)
        self._prev_diff: np.ndarray | None = None

    def frame(self, gray: Sequence[np.ndarray], i: int, last: bool) -> list[tuple[float, float]]:
        """Proposals of frame i, called for i = 0, 1, … in turn; `last`: no frame follows it."""
        p = self.p
        x0, y0, x1, y1 = self.bounds
        nms2 = (p.proposal_nms_px / SCALE) ** 2
        cur = gray[i]
        nxt_diff: np.ndarray | None = None
        if not last:
            nxt_diff = cv2.absdiff(cur, gray[i + 1])
            d_b = nxt_diff
        else:
            d_b = cv2.absdiff(cur, gray[max(i - 2, 0)])
        if i > 0 and self._prev_diff is not None:
            d_a = self._prev_diff
        else:
            d_a = d_b if not last else cv2.absdiff(cur, gray[i])  # a lone frame: no motion
        self._prev_diff = nxt_diff
        # Moving in both directions: the ball's current footprint, not its ghosts. Differences at
        # full resolution (a 2 px ball vanishes in a 1/4 image), box-blurred against noise, then
        # max-pooled to 1/4 resolution where peaks are cheap to find.
        m = cv2.blur(cv2.min(d_a, d_b), (p.blur_px, p.blur_px))
        low8 = cv2.dilate(m, self._pool)[SCALE // 2 :: SCALE, SCALE // 2 :: SCALE]
        low = low8.astype(np.float32)
        noise = _median_u8(low8) + 0.5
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
        return chosen


def _median_u8(a: np.ndarray) -> float:
    """np.median of a uint8 array, exactly, from its histogram (a fifth of the time of a sort)."""
    counts = np.cumsum(np.bincount(a.ravel(), minlength=256))
    n = int(counts[-1])
    hi = int(np.searchsorted(counts, n // 2, side="right"))
    if n % 2:
        return float(hi)
    lo = int(np.searchsorted(counts, n // 2 - 1, side="right"))
    return (lo + hi) / 2.0


def _gray(frame: np.ndarray) -> np.ndarray:
    """A frame as the (h, w) uint8 grey image the detector works on (BGR is converted)."""
    a = np.asarray(frame)
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    if a.ndim != 2:
        raise UsageError(f"frame of shape {a.shape} is not a grey image", hint="pass (h, w) uint8 luma planes")
    if a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    return a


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
    return patch_stack(gray, i, ox, oy, CROP).astype(np.float32)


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
