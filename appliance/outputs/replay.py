"""The virtual replay clip: the court and line from a low viewpoint beside the line, the ball's fitted
3D trajectory in slow motion through the bounce, the contact mark and the distance written on it.

Drawn with OpenCV on a pre-rendered background and encoded with PyAV/libx264 (H.264 in MP4 or TS,
by the file's extension). Nothing here looks at camera images: it is a 3D reconstruction, as paper
001's broadcast replay.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np

from appliance.errors import CourtsideError
from appliance.log import log_event
from appliance.outputs.calls import verdict_text

log = logging.getLogger("courtside.outputs.replay")


class ReplayError(CourtsideError):
    """The replay clip could not be rendered or written."""


@dataclass
class ReplayInput:
    """What the replay needs from a measurement (court mm, CLOCK_MONOTONIC ns)."""

    t_ns: np.ndarray  # (N,) sample times of the fitted trajectory, increasing
    xyz_mm: np.ndarray  # (N, 3) ball centre, court frame
    bounce_t_ns: int
    bounce_x_mm: float
    bounce_y_mm: float
    distance_to_line_mm: float
    ci95_mm: tuple[float, float]
    verdict: str  # IN | OUT | TOO_CLOSE_TO_CALL
    line_width_mm: float = 50.0
    ball_diameter_mm: float = 63.0
    contact_radius_mm: float = 12.0
    title: str = ""


@dataclass
class ReplaySettings:
    width: int = 1920
    height: int = 1080
    fps: float = 50.0
    slow_factor: float = 0.2  # 1 s of play lasts 5 s on screen
    before_s: float = 0.5  # play time shown before the bounce
    after_s: float = 0.25
    hold_s: float = 1.0  # freeze on the contact with the distance
    crf: int = 20
    preset: str = "veryfast"

    @classmethod
    def from_outputs(cls, outputs: Any) -> "ReplaySettings":
        """The clip the config's [outputs] asks for (config.OutputsConfig); None: the defaults."""
        if outputs is None:
            return cls()
        return cls(width=outputs.replay_width, height=outputs.replay_height, fps=outputs.replay_fps)


@dataclass
class ReplayResult:
    path: Path
    frames: int
    width: int
    height: int
    fps: float
    bounce_frame: int  # first frame of the freeze at the contact
    render_ms: float
    bounce_px: tuple[float, float] = (0.0, 0.0)  # where the contact point is drawn
    meta: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- virtual camera
@dataclass
class VirtualCamera:
    K: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    R: np.ndarray

    @classmethod
    def look_at(cls, eye: np.ndarray, target: np.ndarray, width: int, height: int,
                hfov_deg: float = 50.0) -> "VirtualCamera":
        fwd = target - eye
        fwd = fwd / np.linalg.norm(fwd)
        up = np.array([0.0, 0.0, 1.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])  # rows: camera x (right), y (down), z (forward)
        t = -R @ eye
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
        rvec, _ = cv2.Rodrigues(R)
        return cls(K, rvec.reshape(3), t, R)

    def depth(self, pts: np.ndarray) -> np.ndarray:
        return (pts @ self.R.T + self.tvec)[:, 2]

    def project(self, pts: np.ndarray) -> np.ndarray:
        cam = pts @ self.R.T + self.tvec
        z = np.maximum(cam[:, 2:3], 1e-6)
        uv = cam[:, :2] / z
        return uv @ self.K[:2, :2].T + self.K[:2, 2]


def _viewpoint(inp: ReplayInput, width: int, height: int) -> VirtualCamera:
    """Above the line, a couple of metres along it, looking down it: IN/OUT reads as left/right."""
    t = inp.t_ns.astype(np.float64)
    i = int(np.clip(np.searchsorted(t, inp.bounce_t_ns), 1, len(t) - 1))
    vx = float(inp.xyz_mm[i, 0] - inp.xyz_mm[i - 1, 0])
    side = 1.0 if vx >= 0 else -1.0  # the ball comes towards the viewer after the bounce
    bx, by = inp.bounce_x_mm, inp.bounce_y_mm
    lw = inp.line_width_mm
    eye = np.array([bx + side * 2400.0, -lw / 2 + 150.0, 800.0])
    target = np.array([bx, by * 0.5 - lw / 4, 250.0])
    return VirtualCamera.look_at(eye, target, width, height, hfov_deg=40.0)


# --------------------------------------------------------------------------- drawing
_COURT_BGR = (70, 110, 60)
_LINE_BGR = (235, 235, 235)
_BALL_BGR = (40, 220, 240)
_TRAIL_BGR = (60, 180, 255)
_VERDICT_BGR = {"IN": (80, 200, 80), "OUT": (60, 60, 230), "TOO_CLOSE_TO_CALL": (0, 200, 255)}


def _court_polygon(cam: VirtualCamera, pts: np.ndarray) -> np.ndarray | None:
    """Project a court-plane polygon, clipped to what lies in front of the camera."""
    d = cam.depth(pts)
    near = 50.0
    out: list[np.ndarray] = []
    n = len(pts)
    for k in range(n):
        a, b = pts[k], pts[(k + 1) % n]
        da, db = d[k], d[(k + 1) % n]
        if da >= near:
            out.append(a)
        if (da >= near) != (db >= near):
            s = (near - da) / (db - da)
            out.append(a + s * (b - a))
    if len(out) < 3:
        return None
    return cam.project(np.array(out))


def _background(cam: VirtualCamera, inp: ReplayInput, w: int, h: int, scale: float) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    # Sky gradient then the court plane.
    img[:] = (40, 30, 25)
    bx = inp.bounce_x_mm
    big = 40000.0
    court = np.array([[bx - big, -big, 0], [bx + big, -big, 0], [bx + big, big, 0], [bx - big, big, 0]], float)
    poly = _court_polygon(cam, court)
    if poly is not None:
        cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], _COURT_BGR, cv2.LINE_AA, shift=4)
    # A 0.5 m grid so depth reads on screen.
    for gx in np.arange(math.floor((bx - 6000) / 500) * 500, bx + 6000, 500.0):
        seg = _court_polygon(cam, np.array([[gx, -3000, 0], [gx, 3000, 0], [gx + 1, 3000, 0], [gx + 1, -3000, 0]]))
        if seg is not None:
            cv2.polylines(img, [np.round(seg * 16).astype(np.int32)], True, (80, 125, 70), 1, cv2.LINE_AA, shift=4)
    # The painted line: -line_width <= y <= 0.
    lw = inp.line_width_mm
    line = np.array([[bx - big, -lw, 0], [bx + big, -lw, 0], [bx + big, 0, 0], [bx - big, 0, 0]], float)
    poly = _court_polygon(cam, line)
    if poly is not None:
        cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], _LINE_BGR, cv2.LINE_AA, shift=4)
    # Which side is which, written on the court.
    for label, y in (("OUT", 400.0), ("IN", -400.0 - lw)):
        p = np.array([[bx, y, 0.0]])
        if cam.depth(p)[0] > 100:
            u, v = cam.project(p)[0]
            cv2.putText(img, label, (int(u), int(v)), cv2.FONT_HERSHEY_SIMPLEX, 1.2 * scale, (150, 190, 150),
                        max(1, int(2 * scale)), cv2.LINE_AA)
    return img


def _text(img: np.ndarray, text: str, org: tuple[int, int], size: float, color: tuple[int, int, int],
          thick: int) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, size, (0, 0, 0), thick + 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, size, color, thick, cv2.LINE_AA)


# --------------------------------------------------------------------------- from a measurement
def has_flight(bounce: Any) -> bool:
    """Whether a measured bounce carries a fitted flight to replay (the ballistic fit's two arcs;
    paper 001's 2D method gives a contact point only)."""
    return bool(np.any(np.asarray(bounce.v_in_mm_s, float)) or np.any(np.asarray(bounce.v_out_mm_s, float)))


def flight_samples(bounce: Any, ball_radius_mm: float, before_s: float = 0.6, after_s: float = 0.4,
                   n: int = 201) -> tuple[np.ndarray, np.ndarray]:
    """The fitted two-arc flight around the contact, sampled for the replay (no drag): times (ns)
    and ball centres (court mm)."""
    from appliance.analysis.bounce import flight_positions

    dt = np.linspace(-before_s, after_s, n)
    pos = flight_positions(bounce, dt, ball_radius_mm)
    pos[:, 2] = np.maximum(pos[:, 2], ball_radius_mm)
    return (int(bounce.t_ns) + (dt * 1e9).astype(np.int64)), pos


def replay_input(bounce: Any, verdict: str, distance_to_line_mm: float, ci95_mm: tuple[float, float],
                 line_width_mm: float, ball_diameter_mm: float, contact_radius_mm: float, title: str = "") -> ReplayInput:
    """What the replay of a measured bounce (analysis.bounce.Bounce) shows, with the call as announced."""
    if not has_flight(bounce):
        raise ReplayError("this bounce has no fitted flight to replay (paper 001's 2D method gives the contact only)",
                          hint="measure with the ballistic method (--method ballistic) for a replay")
    t_ns, xyz = flight_samples(bounce, ball_diameter_mm / 2.0)
    return ReplayInput(t_ns, xyz, int(bounce.t_ns), float(bounce.x_mm), float(bounce.y_mm), float(distance_to_line_mm),
                       (float(ci95_mm[0]), float(ci95_mm[1])), str(verdict), line_width_mm, ball_diameter_mm,
                       contact_radius_mm, title=title)


# --------------------------------------------------------------------------- rendering
def render_replay(inp: ReplayInput, out_path: str | Path, settings: ReplaySettings | None = None) -> ReplayResult:
    """Render and encode the clip; returns where it is and what it holds."""
    s = settings or ReplaySettings()
    t0 = time.perf_counter()
    out = Path(out_path)
    if inp.t_ns.ndim != 1 or inp.xyz_mm.shape != (len(inp.t_ns), 3) or len(inp.t_ns) < 2:
        raise ReplayError("the fitted trajectory needs at least two (t, x, y, z) samples",
                          hint="render a replay only for a measurement with a bounce")
    w, h = int(s.width) // 2 * 2, int(s.height) // 2 * 2
    scale = h / 1080.0
    cam = _viewpoint(inp, w, h)
    bg = _background(cam, inp, w, h, scale)
    ball_r = inp.ball_diameter_mm / 2.0
    contact = np.array([[inp.bounce_x_mm, inp.bounce_y_mm, 0.0]])
    bounce_px = tuple(float(v) for v in cam.project(contact)[0])
    t_traj = (inp.t_ns - inp.bounce_t_ns).astype(np.float64) / 1e9
    lo = max(-s.before_s, float(t_traj[0]))
    hi = min(s.after_s, float(t_traj[-1]))
    n_play = max(2, int(round((hi - lo) / s.slow_factor * s.fps)) + 1)
    play_t = np.linspace(lo, hi, n_play)
    hold_n = int(round(s.hold_s * s.fps))
    verdict = verdict_text(inp.verdict, inp.distance_to_line_mm)
    vcolor = _VERDICT_BGR.get(inp.verdict, (220, 220, 220))
    lo_ci, hi_ci = inp.ci95_mm

    out.parent.mkdir(parents=True, exist_ok=True)
    fmt = "mpegts" if out.suffix.lower() == ".ts" else "mp4"
    tmp = out.with_name(out.name + ".part")
    try:
        container = av.open(str(tmp), mode="w", format=fmt)
    except (OSError, av.FFmpegError) as exc:
        raise ReplayError(f"cannot write replay {out}: {exc}", hint="check outputs.dir") from None
    frames = 0
    bounce_frame = -1
    try:
        from fractions import Fraction

        stream = container.add_stream("libx264", rate=Fraction(s.fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": str(s.crf), "preset": s.preset, "profile": "high", "g": str(int(s.fps))}
        trail: list[tuple[float, float]] = []

        def emit(img: np.ndarray) -> None:
            nonlocal frames
            vf = av.VideoFrame.from_ndarray(img, format="bgr24")
            vf.pts = frames
            for pkt in stream.encode(vf):
                container.mux(pkt)
            frames += 1

        def draw(tp: float, held: bool) -> np.ndarray:
            img = bg.copy()
            pos = np.array([[float(np.interp(tp, t_traj, inp.xyz_mm[:, k])) for k in range(3)]])
            after = tp >= 0.0
            if after or held:
                _draw_contact(img, cam, inp, scale)
            d = cam.depth(pos)[0]
            if d > 100:
                uv = cam.project(pos)[0]
                shadow = cam.project(np.array([[pos[0, 0], pos[0, 1], 0.0]]))[0]
                r_px = max(2.0, ball_r * cam.K[0, 0] / d)
                if len(trail) > 1:
                    pts = np.round(np.array(trail) * 16).astype(np.int32)
                    cv2.polylines(img, [pts], False, _TRAIL_BGR, max(1, int(3 * scale)), cv2.LINE_AA, shift=4)
                if not held:
                    cv2.ellipse(img, (int(shadow[0]), int(shadow[1])), (int(r_px), max(1, int(r_px * 0.3))), 0, 0, 360,
                                (40, 60, 35), -1, cv2.LINE_AA)
                layer = img.copy() if held else img
                cv2.circle(layer, (int(round(uv[0] * 16)), int(round(uv[1] * 16))), int(round(r_px * 16)),
                           _BALL_BGR, -1, cv2.LINE_AA, shift=4)
                if held:  # see-through ball: the contact mark under it must stay visible
                    cv2.addWeighted(layer, 0.35, img, 0.65, 0, dst=img)
                    _draw_contact(img, cam, inp, scale)
                if not held:
                    trail.append((float(uv[0]), float(uv[1])))
            # Captions.
            _text(img, inp.title or "COURTSIDE REPLAY", (int(30 * scale), int(50 * scale)), 0.9 * scale,
                  (230, 230, 230), max(1, int(2 * scale)))
            _text(img, f"x{s.slow_factor:g}  t={tp * 1000:+.0f} ms", (int(30 * scale), h - int(30 * scale)),
                  0.8 * scale, (200, 200, 200), max(1, int(2 * scale)))
            if after or held:
                _text(img, verdict, (int(30 * scale), int(120 * scale)), 2.0 * scale, vcolor, max(2, int(4 * scale)))
                _text(img, f"95% interval {lo_ci:+.0f} .. {hi_ci:+.0f} mm", (int(30 * scale), int(170 * scale)),
                      0.9 * scale, (230, 230, 230), max(1, int(2 * scale)))
                _draw_top_inset(img, inp, scale)
            return img

        held_done = False
        for tp in play_t:
            if not held_done and tp >= 0.0:
                bounce_frame = frames
                still = draw(0.0, True)
                for _ in range(hold_n):
                    emit(still)
                held_done = True
            emit(draw(float(tp), False))
        for pkt in stream.encode(None):
            container.mux(pkt)
    except (OSError, av.FFmpegError) as exc:
        container.close()
        tmp.unlink(missing_ok=True)
        raise ReplayError(f"cannot encode replay {out}: {exc}", hint="check free space in outputs.dir") from None
    container.close()
    tmp.replace(out)  # a reader never sees half a clip
    ms = (time.perf_counter() - t0) * 1000
    log_event(log, "replay_written", path=str(out), frames=frames, width=w, height=h, render_ms=round(ms))
    return ReplayResult(out, frames, w, h, s.fps, bounce_frame, ms, bounce_px)


def _draw_contact(img: np.ndarray, cam: VirtualCamera, inp: ReplayInput, scale: float) -> None:
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    r = max(inp.contact_radius_mm, 3.0)
    ring = np.stack([inp.bounce_x_mm + r * np.cos(ang), inp.bounce_y_mm + r * np.sin(ang), np.zeros_like(ang)], 1)
    poly = _court_polygon(cam, ring)
    color = _VERDICT_BGR.get(inp.verdict, (220, 220, 220))
    if poly is not None:
        cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], color, cv2.LINE_AA, shift=4)
    # Dimension from the line's outer edge (y = 0) to the contact point, with the distance on it.
    a = np.array([[inp.bounce_x_mm, 0.0, 0.0], [inp.bounce_x_mm, inp.bounce_y_mm, 0.0]])
    if (cam.depth(a) > 50).all():
        (u0, v0), (u1, v1) = cam.project(a)
        cv2.line(img, (int(u0), int(v0)), (int(u1), int(v1)), (255, 255, 255), max(1, int(2 * scale)), cv2.LINE_AA)
        _text(img, f"{inp.distance_to_line_mm:+.0f} mm", (int(max(u0, u1) + 20 * scale), int((v0 + v1) / 2)),
              1.0 * scale, (255, 255, 255), max(1, int(2 * scale)))


def _draw_top_inset(img: np.ndarray, inp: ReplayInput, scale: float) -> None:
    """Top view at true scale around the contact: line edge, mark, interval (the number to trust)."""
    h, w = img.shape[:2]
    size = int(360 * scale)
    if size < 60:
        return
    x0, y0 = w - size - int(30 * scale), h - size - int(30 * scale)
    span_mm = max(150.0, 3 * abs(inp.distance_to_line_mm) + 2 * inp.contact_radius_mm, inp.line_width_mm * 2.5)
    px_per_mm = size / span_mm
    cx = x0 + size / 2  # inset centre = the line's outer edge (y = 0) at the contact's x
    cy = y0 + size / 2

    def u(y_mm: float) -> int:  # court y (positive = OUT) goes right
        return int(round(cx + (y_mm - inp.bounce_y_mm / 2) * px_per_mm))

    cv2.rectangle(img, (x0, y0), (x0 + size, y0 + size), _COURT_BGR, -1)
    cv2.rectangle(img, (u(-inp.line_width_mm), y0), (u(0.0), y0 + size), _LINE_BGR, -1)
    lo, hi = inp.ci95_mm
    color = _VERDICT_BGR.get(inp.verdict, (220, 220, 220))
    cv2.circle(img, (u(inp.bounce_y_mm), int(cy)), max(2, int(inp.contact_radius_mm * px_per_mm)), color, -1, cv2.LINE_AA)
    # The 95 % interval of the contact point, drawn over the mark.
    yb = int(cy + max(3, inp.contact_radius_mm * px_per_mm) + 12 * scale)
    cv2.line(img, (u(lo), yb), (u(hi), yb), (0, 200, 255), max(2, int(4 * scale)))
    for end in (lo, hi):
        cv2.line(img, (u(end), yb - int(8 * scale)), (u(end), yb + int(8 * scale)), (0, 200, 255), max(1, int(2 * scale)))
    cv2.rectangle(img, (x0, y0), (x0 + size, y0 + size), (230, 230, 230), max(1, int(2 * scale)))
    _text(img, "top view", (x0 + int(10 * scale), y0 + int(30 * scale)), 0.7 * scale, (230, 230, 230), max(1, int(scale)))
