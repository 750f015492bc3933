"""Ready-made court worlds: `begira` (paper 001's set-up, one shot) and `rally` (a shot every
period_s, forever). The seed picks everything: camera pose and lens, the shot, the distractors.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from appliance.errors import UsageError
from hw_mocks.camera_model import PinholeCamera
from hw_mocks.physics import BallParams, Flight
from hw_mocks.scene import CourtWorld, PaintedRect, PlayerSpec, SceneConfig, Wall, Board

PRESETS = ("begira", "rally")
BALLS: dict[str, BallParams] = {
    "pelota": BallParams(diameter_mm=63.0, restitution=0.55, friction=0.30),
    "tennis": BallParams(diameter_mm=67.0, restitution=0.75, friction=0.55),
    "tabletennis": BallParams(diameter_mm=40.0, restitution=0.90, friction=0.25),
}
# Quadratic drag k = ρ·Cd·A / (2m), in 1/mm: used when drag=True.
DRAG_K_PER_MM = {"pelota": 7.5e-6, "tennis": 2.0e-5, "tabletennis": 1.2e-4}
BALL_ALBEDO = {"pelota": 0.85, "tennis": 0.70, "tabletennis": 0.90}
RESOLUTIONS = {"720p": (1280, 720), "1080p": (1920, 1080)}

STRETCH_X_MM = (500.0, 9000.0)  # bounces lie this far along the line from the camera
NEAR_LINE_MM = 200.0  # ... and within this distance of the line's outer edge
SPEED_MM_S = (20_000.0, 30_000.0)


def frame_camera(eye_mm: np.ndarray, points_mm: np.ndarray, width: int, height: int,
                 dist: np.ndarray | None = None, margin: float = 0.08) -> PinholeCamera:
    """A camera at eye_mm aimed (with the best roll) to fit points_mm with a margin, longest focal."""
    dirs = points_mm - eye_mm
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    target = eye_mm + dirs.mean(axis=0) * 1000.0
    best: tuple[float, float] = (-1.0, 0.0)
    for roll in np.linspace(-60.0, 60.0, 49):
        cam = PinholeCamera.look_at(eye_mm, target, 1.0, width, height, roll_deg=roll)
        pc = cam.to_camera(points_mm)
        xn, yn = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        f = (1 - margin) * min(width / 2 / np.abs(xn).max(), height / 2 / np.abs(yn).max())
        if f > best[0]:
            best = (f, roll)
    return PinholeCamera.look_at(eye_mm, target, best[0], width, height, dist=dist, roll_deg=best[1])


def court_lines(line_width_mm: float) -> tuple[PaintedRect, ...]:
    """Transverse lines every 3.5 m (a frontón's cuadros) and an inner parallel line: their corners
    are the court marks for calibration."""
    lw = 50.0
    out = [PaintedRect(x - lw / 2, x + lw / 2, -9000.0, -line_width_mm) for x in np.arange(-3500.0, 21001.0, 3500.0)]
    out.append(PaintedRect(-4000.0, 22000.0, -4000.0 - lw, -4000.0))
    return tuple(out)


def random_shot(rng: np.random.Generator, t_contact_s: float, ball: BallParams,
                x_range_mm: tuple[float, float] = STRETCH_X_MM) -> Flight:
    """A shot at 20–30 m/s bouncing at x in x_range, within ±20 cm of the line, at t_contact_s."""
    x = rng.uniform(*x_range_mm)
    y = rng.uniform(-NEAR_LINE_MM, NEAR_LINE_MM)
    speed = rng.uniform(*SPEED_MM_S)
    heading = np.radians(rng.uniform(-35.0, 35.0)) + (np.pi if rng.random() < 0.5 else 0.0)
    descent = np.radians(rng.uniform(6.0, 16.0))
    v_in = speed * np.array([np.cos(descent) * np.cos(heading), np.cos(descent) * np.sin(heading), -np.sin(descent)])
    t_start = t_contact_s - rng.uniform(0.35, 0.6)
    return Flight.through_bounce((x, y), t_contact_s, v_in, ball, t_start, t_contact_s + 1.2)


@dataclass
class RallyFlights:
    """An endless rally: shot k bounces near the line at k·period + 0.4–0.6·period, generated on demand."""

    seed: int
    period_s: float
    ball: BallParams
    infinite: bool = True
    _cache: dict[int, Flight] = field(default_factory=dict)

    def flight(self, k: int) -> Flight:
        fl = self._cache.get(k)
        if fl is None:
            rng = np.random.default_rng([self.seed, k, 0xBA11])
            t_c = (k + rng.uniform(0.4, 0.6)) * self.period_s
            fl = random_shot(rng, t_c, self.ball)
            fl.t_end_s = min(fl.t_end_s, (k + 1) * self.period_s)
            fl.t_start_s = max(fl.t_start_s, k * self.period_s)
            if len(self._cache) > 256:
                self._cache.pop(next(iter(self._cache)))
            self._cache[k] = fl
        return fl

    def flights_between(self, t0_s: float, t1_s: float) -> list[Flight]:
        k0 = max(int(np.floor(t0_s / self.period_s)), 0)
        k1 = int(np.floor(t1_s / self.period_s))
        return [f for f in (self.flight(k) for k in range(k0, k1 + 1)) if f.t_end_s >= t0_s and f.t_start_s <= t1_s]


def _lens(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(-0.09, -0.02), rng.uniform(0.0, 0.04), rng.uniform(-5e-4, 5e-4),
                     rng.uniform(-5e-4, 5e-4), 0.0])


def _stretch_points(line_width_mm: float) -> np.ndarray:
    xs = np.array([STRETCH_X_MM[0] - 300.0, STRETCH_X_MM[1] + 300.0])
    return np.array([[x, y, 0.0] for x in xs for y in (-600.0, 600.0)] + [[x, 0.0, 900.0] for x in xs])


def _camera(view: str, rng: np.random.Generator, width: int, height: int, line_width_mm: float) -> PinholeCamera:
    if view == "a":  # beside the line at its near end, 3 m high (paper 001)
        eye = np.array([rng.uniform(-300.0, 0.0), rng.uniform(1800.0, 2600.0), rng.uniform(2900.0, 3100.0)])
    elif view == "b":  # the other end of the stretch, looking back
        eye = np.array([rng.uniform(9300.0, 9800.0), rng.uniform(1800.0, 2600.0), rng.uniform(3000.0, 3400.0)])
    else:
        raise UsageError(f"unknown camera viewpoint {view!r}", hint="use camera='a' or camera='b'")
    return frame_camera(eye, _stretch_points(line_width_mm), width, height, dist=_lens(rng))


def _players(rng: np.random.Generator, n: int) -> tuple[PlayerSpec, ...]:
    out = []
    for i in range(n):
        if i == 0:  # walks up and down inside the court
            a = (rng.uniform(1000, 3000), rng.uniform(-5000, -2500))
            b = (rng.uniform(6000, 9000), rng.uniform(-5000, -2500))
        else:  # crosses near the line, where the ball flies
            a = (rng.uniform(2000, 7000), rng.uniform(-3500, -2500))
            b = (a[0] + rng.uniform(-1500, 1500), rng.uniform(-900, -500))
        out.append(PlayerSpec(a, b, speed_mm_s=rng.uniform(900, 2000), height_mm=rng.uniform(1650, 1950),
                              shirt_albedo=rng.uniform(0.3, 0.8), trousers_albedo=rng.uniform(0.08, 0.3),
                              phase_s=rng.uniform(0, 10)))
    return tuple(out)


def _away_from(rng: np.random.Generator, avoid_xy: list[tuple[float, float]], min_mm: float) -> tuple[float, float]:
    for _ in range(100):
        p = (rng.uniform(1000, 8500), rng.uniform(-1500, 1500))
        if all(np.hypot(p[0] - a[0], p[1] - a[1]) > min_mm for a in avoid_xy):
            return p
    return p


def ball_in_view(camera: PinholeCamera, flight: Flight, times_s: np.ndarray) -> bool:
    """Whether the ball's centre is in the image (and in the lens's field) at every one of times_s."""
    pts = flight.position(np.asarray(times_s, float))
    if not np.all(np.isfinite(pts)) or not np.all(camera.in_field(pts)):
        return False
    uv = camera.project(pts)
    return bool(np.all((uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height - 1)))


def _bounce_seen(camera: PinholeCamera, flight: Flight, seen_s: float, fps: float) -> bool:
    """Whether the ball's centre is in the image at every frame time within seen_s of the contact."""
    t_c = flight.bounces[0].t_s
    k = np.arange(1, int(np.ceil(seen_s * fps)) + 1) / fps
    return ball_in_view(camera, flight, np.concatenate([t_c - k, t_c + k]))


def make_world(preset: str = "begira", seed: int = 0, **overrides: Any) -> CourtWorld:
    """A CourtWorld for `preset` and `seed`.

    Preset options: ball ("pelota"|"tennis"|"tabletennis"), drag (bool), resolution ("720p"|"1080p"),
    camera ("a"|"b"), period_s (rally), t_contact_s (begira, default 1.5), players (count),
    board (bool: a chessboard on the court for calibration), seen_s (begira: redraw the shot until
    the camera sees the ball for seen_s before and after the bounce). Any other keyword replaces the
    SceneConfig field of that name (fps, exposure_us, gain_db, noise, row_delay_us, …).
    """
    if preset not in PRESETS:
        raise UsageError(f"unknown preset {preset!r}", hint=f"choose one of: {', '.join(PRESETS)}")
    o = dict(overrides)
    ball_name = o.pop("ball", "pelota")
    if ball_name not in BALLS:
        raise UsageError(f"unknown ball {ball_name!r}", hint=f"choose one of: {', '.join(BALLS)}")
    ball = BALLS[ball_name]
    if o.pop("drag", False):
        ball = dataclasses.replace(ball, drag_k=DRAG_K_PER_MM[ball_name])
    resolution = o.pop("resolution", "720p")
    if resolution not in RESOLUTIONS:
        raise UsageError(f"unknown resolution {resolution!r}", hint="use 720p or 1080p")
    width, height = RESOLUTIONS[resolution]
    width, height = int(o.pop("width", width)), int(o.pop("height", height))
    view = o.pop("camera", "a")
    period_s = float(o.pop("period_s", 4.0))
    t_contact_s = float(o.pop("t_contact_s", 1.5))
    n_players = o.pop("players", 1 if preset == "begira" else 2)
    want_board = bool(o.pop("board", False))
    seen_s = float(o.pop("seen_s", 0.0))

    # Separate streams so that e.g. camera "b" sees the very same rally as camera "a".
    rng_cam = np.random.default_rng([seed, 1, 0 if view == "a" else 1])
    rng_shot = np.random.default_rng([seed, 2])
    rng_scene = np.random.default_rng([seed, 3])
    line_width = float(o.pop("line_width_mm", 50.0))
    camera = o.pop("camera_model", None) or _camera(view, rng_cam, width, height, line_width)
    if preset == "begira":
        flights: Any = [random_shot(rng_shot, t_contact_s, ball)]
        # seen_s > 0: redraw the shot until the camera sees its bounce (the ball's centre in the
        # image for seen_s before and after the contact), as a test set of visible bounces needs.
        for _ in range(500):
            if seen_s <= 0 or _bounce_seen(camera, flights[0], seen_s, float(o.get("fps", 50.0))):
                break
            flights = [random_shot(rng_shot, t_contact_s, ball)]
        bounce_xy = [(flights[0].bounces[0].x_mm, flights[0].bounces[0].y_mm)]
    else:
        if period_s <= 1.0:
            raise UsageError(f"period_s={period_s} is too short", hint="use at least 1 s between shots")
        flights = RallyFlights(seed, period_s, ball)
        bounce_xy = [(4500.0, 0.0)]
    players = n_players if isinstance(n_players, tuple) else _players(rng_scene, int(n_players))
    patch = _away_from(rng_scene, bounce_xy, 1500.0)
    resting = _away_from(rng_scene, bounce_xy + [patch], 1500.0)
    board = Board((rng_scene.uniform(2000, 4000), 400.0), square_mm=100.0, cols=9, rows=7) if want_board else None
    cfg = SceneConfig(
        camera=camera,
        fps=50.0,
        exposure_us=2000.0,
        gain_db=6.0,
        seed=seed,
        preset=preset,
        court_albedo=float(rng_scene.uniform(0.26, 0.36)),
        line_width_mm=line_width,
        lines=court_lines(line_width),
        walls=(Wall("x", 24000.0), Wall("y", -10000.0, albedo=0.4)),
        lighting=float(rng_scene.uniform(45.0, 60.0)),
        light_dir=(float(rng_scene.uniform(-0.4, 0.4)), float(rng_scene.uniform(-0.4, 0.4)), 1.0),
        ball=ball,
        ball_albedo=BALL_ALBEDO[ball_name],
        flights=flights,
        players=players,
        patch_xy_mm=patch,
        resting_ball_xy_mm=resting,
        board=board,
    )
    names = {f.name for f in dataclasses.fields(SceneConfig)}
    unknown = sorted(set(o) - names)
    if unknown:
        raise UsageError(f"unknown world option(s): {', '.join(unknown)}",
                         hint="see make_world's docstring and SceneConfig for the names")
    cfg = dataclasses.replace(cfg, **o)
    return CourtWorld(cfg)
