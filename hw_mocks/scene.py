"""The synthetic court world: a textured, lit court with a painted line, a flying ball, players and
distractors, seen through a PinholeCamera with a real shutter, gain and sensor noise.

Image model (per pixel): pre-gain signal S = radiance · exposure_ms (DN at 0 dB); the output is
G·(S + n·sqrt(S/e_per_dn + read_noise²)) with G = 10^(gain_db/20), rounded and clipped to 0..255.
Speed: the static background (radiance, its noise std per exposure/gain) is computed once; each
frame adds a view of a cached noise bank at a random offset and re-renders only the bounding boxes
of what moves (ball, its shadow, players).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from appliance.errors import UsageError
from appliance.log import log_event
from hw_mocks.camera_model import PinholeCamera
from hw_mocks.physics import BallParams, Flight

log = logging.getLogger("courtside.hw_mocks.scene")

_BIG = 1e7  # mm: "infinite" extent of a painted rectangle


# ------------------------------------------------------------------------------ scene records
@dataclass(frozen=True)
class PaintedRect:
    """An axis-aligned painted rectangle on the court (mm)."""

    x0: float
    x1: float
    y0: float
    y1: float
    albedo: float = 0.8


@dataclass(frozen=True)
class Wall:
    """A vertical wall: the plane `axis` = at_mm (axis "x" or "y"), up to height_mm."""

    axis: str
    at_mm: float
    albedo: float = 0.45
    height_mm: float = 10_000.0


@dataclass(frozen=True)
class Board:
    """A chessboard laid on the court: `cols`×`rows` squares from origin, axis-aligned."""

    origin_xy_mm: tuple[float, float]
    square_mm: float = 100.0
    cols: int = 8
    rows: int = 6
    dark_albedo: float = 0.06
    light_albedo: float = 0.85

    def inner_corners(self) -> np.ndarray:
        xs = self.origin_xy_mm[0] + self.square_mm * np.arange(1, self.cols)
        ys = self.origin_xy_mm[1] + self.square_mm * np.arange(1, self.rows)
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx.ravel(), gy.ravel()], axis=1)


@dataclass(frozen=True)
class PlayerSpec:
    """A walking player: to and fro between two court points (mm) at `speed_mm_s`."""

    start_xy_mm: tuple[float, float]
    end_xy_mm: tuple[float, float]
    speed_mm_s: float = 1500.0
    height_mm: float = 1800.0
    shirt_albedo: float = 0.55
    trousers_albedo: float = 0.15
    skin_albedo: float = 0.45
    phase_s: float = 0.0


@dataclass(frozen=True)
class FrameTruth:
    t_ns: int
    center_mm: tuple[float, float, float] | None
    center_px: tuple[float, float] | None
    radius_px: float | None
    visible: bool
    occluded: bool
    exposure_us: float
    gain_db: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "t_ns": int(self.t_ns),
            "center_mm": None if self.center_mm is None else [float(v) for v in self.center_mm],
            "center_px": None if self.center_px is None else [float(v) for v in self.center_px],
            "radius_px": None if self.radius_px is None else float(self.radius_px),
            "visible": bool(self.visible),
            "occluded": bool(self.occluded),
            "exposure_us": float(self.exposure_us),
            "gain_db": float(self.gain_db),
        }


@dataclass(frozen=True)
class BounceTruth:
    t_ns: int
    x_mm: float
    y_mm: float
    distance_to_line_mm: float  # = y of the contact point; positive = OUT

    def to_dict(self) -> dict[str, Any]:
        return {"t_ns": int(self.t_ns), "x_mm": self.x_mm, "y_mm": self.y_mm, "distance_to_line_mm": self.distance_to_line_mm}


class FlightSource(Protocol):
    """Where the world's flights come from: a finite list or an endless (lazy) rally."""

    infinite: bool

    def flights_between(self, t0_s: float, t1_s: float) -> list[Flight]: ...


@dataclass
class FlightList:
    flights: list[Flight]
    infinite: bool = False

    def flights_between(self, t0_s: float, t1_s: float) -> list[Flight]:
        return [f for f in self.flights if f.t_end_s >= t0_s and f.t_start_s <= t1_s]


@dataclass
class SceneConfig:
    camera: PinholeCamera
    fps: float = 50.0
    exposure_us: float = 2000.0
    gain_db: float = 6.0
    seed: int = 0
    preset: str = "custom"
    # court and lighting
    court_albedo: float = 0.32
    court_texture: float = 0.10  # relative amplitude of the albedo texture
    line_width_mm: float = 50.0
    line_albedo: float = 0.80
    lines: tuple[PaintedRect, ...] = ()  # further painted lines (court marks)
    walls: tuple[Wall, ...] = ()
    sky_albedo: float = 0.08  # whatever a ray hits that is neither court nor wall
    lighting: float = 50.0  # radiance of albedo 1 under full light, DN per ms of exposure at 0 dB
    ambient: float = 0.45  # share of the light that is diffuse (not blocked by the ball's shadow)
    light_dir: tuple[float, float, float] = (0.25, -0.35, 1.0)  # towards the main light
    light_variation: float = 0.12  # slow spatial variation of the light (spotlight pools)
    # ball
    ball: BallParams = field(default_factory=BallParams)
    ball_albedo: float = 0.85
    flights: Any = field(default_factory=list)  # list[Flight] or a FlightSource
    shading: bool = True  # False: flat albedo (anti-aliasing tests only)
    shadows: bool = True
    blur: bool = True  # integrate the ball over the exposure time
    # distractors
    players: tuple[PlayerSpec, ...] = ()
    patch_xy_mm: tuple[float, float] | None = None  # bright static ball-sized painted patch
    patch_albedo: float = 0.95
    resting_ball_xy_mm: tuple[float, float] | None = None  # a second ball lying on the court
    board: Board | None = None
    # sensor
    noise: float = 1.0  # scale of the sensor noise (0 = none)
    e_per_dn: float = 4.0  # electrons per DN at 0 dB (shot noise)
    read_noise_dn: float = 0.8  # read noise in DN at 0 dB
    row_delay_us: float = 0.0  # rolling shutter: delay between consecutive rows (0 = global)

    def __post_init__(self) -> None:
        if not isinstance(self.flights, (list, tuple)) and not hasattr(self.flights, "flights_between"):
            raise UsageError("SceneConfig.flights must be a list of Flight or a FlightSource")


# ------------------------------------------------------------------------------ helpers
_NOISE_BANK: dict[tuple[int, int], np.ndarray] = {}
_NOISE_FIELDS = 6
_NOISE_PAD = 4  # offsets 0..4 px: 25 views per field; the noise std is misaligned by at most 2 px
_FIX = 16.0  # fixed point: frames are composed in int16 sixteenths of a DN (two cheap passes per frame)


def _noise_bank(h: int, w: int) -> np.ndarray:
    """Shared standard-normal fields; a frame takes one at a random offset (cheap and seeded)."""
    key = (h, w)
    bank = _NOISE_BANK.get(key)
    if bank is None:
        rng = np.random.default_rng(0x5EED)
        bank = rng.standard_normal((_NOISE_FIELDS, h + _NOISE_PAD, w + _NOISE_PAD), dtype=np.float32)
        _NOISE_BANK[key] = bank
    return bank


def _box_cover(v: np.ndarray, h: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Fraction of a pixel footprint [v − h/2, v + h/2] inside [lo, hi] (linear-ramp AA)."""
    a = np.maximum(v - 0.5 * h, lo)
    b = np.minimum(v + 0.5 * h, hi)
    return np.clip((b - a) / h, 0.0, 1.0)


def _value_noise(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, size: int = 256) -> np.ndarray:
    """Smooth tiling noise (≈ unit std) sampled at lattice coordinates u, v (float32 maps)."""
    lat = rng.standard_normal((size, size)).astype(np.float32)
    lat = gaussian_filter(lat, 1.0, mode="wrap")
    lat /= lat.std() + 1e-9
    mu = np.mod(u, size).astype(np.float32)
    mv = np.mod(v, size).astype(np.float32)
    if max(mu.shape) < 32767:
        return cv2.remap(lat, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    # cv2.remap takes maps below 32767 on a side (a wall filling most of a wide view, flattened
    # to one row, is longer): sample the flattened coordinates in rows of 4096
    flat_u, flat_v = mu.ravel(), mv.ravel()
    n = flat_u.size
    pad = (-n) % 4096
    fu = np.concatenate([flat_u, np.zeros(pad, np.float32)]).reshape(-1, 4096)
    fv = np.concatenate([flat_v, np.zeros(pad, np.float32)]).reshape(-1, 4096)
    out = cv2.remap(lat, fu, fv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).ravel()[:n]
    return out.reshape(mu.shape)


def _v3(xy: np.ndarray, z: float) -> np.ndarray:
    return np.array([xy[0], xy[1], z])


def _limb_points(spec: PlayerSpec, t_s: float) -> tuple[list[tuple[np.ndarray, np.ndarray, float, float]], np.ndarray]:
    """Capsules (p0, p1, radius_mm, albedo) of a walking player at t_s, and its hip point."""
    a = np.array(spec.start_xy_mm, dtype=np.float64)
    b = np.array(spec.end_xy_mm, dtype=np.float64)
    length = float(np.linalg.norm(b - a)) or 1.0
    s = (t_s + spec.phase_s) * spec.speed_mm_s
    period = 2 * length
    s = s % period
    forward = s < length
    along = s if forward else period - s
    heading = (b - a) / length * (1.0 if forward else -1.0)
    base = a + (b - a) * (along / length)
    H = spec.height_mm
    side = np.array([-heading[1], heading[0]])
    stride_hz = spec.speed_mm_s / (0.8 * H)  # steps per second ∝ speed / leg length
    swing = 0.45 * np.sin(2 * np.pi * stride_hz * (t_s + spec.phase_s))
    hip = np.array([base[0], base[1], 0.53 * H])
    shoulder = np.array([base[0], base[1], 0.82 * H])
    head = np.array([base[0], base[1], 0.93 * H])
    limbs: list[tuple[np.ndarray, np.ndarray, float, float]] = []
    leg = 0.53 * H
    for sgn in (1.0, -1.0):
        hp = hip + _v3(side * sgn * 0.06 * H, 0.0)
        ang = sgn * swing
        knee = hp + _v3(heading * np.sin(ang) * leg * 0.5, -np.cos(ang) * leg * 0.5)
        shin_ang = ang - 0.3 * max(0.0, -sgn * swing)  # the back leg bends
        foot = knee + _v3(heading * np.sin(shin_ang) * leg * 0.5, -np.cos(shin_ang) * leg * 0.5)
        foot[2] = max(foot[2], 40.0)
        limbs.append((hp, knee, 0.045 * H, spec.trousers_albedo))
        limbs.append((knee, foot, 0.035 * H, spec.trousers_albedo))
        sh = shoulder + _v3(side * sgn * 0.12 * H, 0.0)
        arm_ang = -sgn * swing * 0.8
        elbow = sh + _v3(heading * np.sin(arm_ang) * 0.17 * H, -np.cos(arm_ang) * 0.17 * H)
        hand = elbow + _v3(heading * np.sin(arm_ang + 0.3) * 0.16 * H, -np.cos(arm_ang + 0.3) * 0.16 * H)
        limbs.append((sh, elbow, 0.03 * H, spec.shirt_albedo))
        limbs.append((elbow, hand, 0.025 * H, spec.skin_albedo))
    limbs.append((hip, shoulder, 0.11 * H, spec.shirt_albedo))
    limbs.append((head, head, 0.065 * H, spec.skin_albedo))
    return limbs, hip


Rect = tuple[int, int, int, int]  # y0, y1, x0, x1 (half-open)
_RAY_GRID_PX = 8


def _frame_rays(cam: PinholeCamera) -> np.ndarray:
    """World ray directions (h, w, 3) of every pixel. Undistorting a million points is slow (~0.6 s),
    so the normalized coordinates are undistorted exactly on an 8 px grid and interpolated by a
    bicubic spline in float64: they are smooth in the pixel coordinates, the error is ~1e-7 px.
    (cv2.remap did this before: its interpolation weights are fixed point, and the rays it gave
    were off by up to 0.39 px, periodic with the grid; the court, its lines and the ball's shadow
    were drawn that far from where the camera model puts them.)"""
    from scipy.interpolate import RectBivariateSpline

    h, w = cam.height, cam.width
    g = _RAY_GRID_PX
    gu = np.arange(-g, w + 2 * g, g, dtype=np.float64)
    gv = np.arange(-g, h + 2 * g, g, dtype=np.float64)
    mu, mv = np.meshgrid(gu, gv)
    n = cam.undistort_px(np.stack([mu.ravel(), mv.ravel()], axis=1)).reshape(len(gv), len(gu), 2)
    pu, pv = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    xn = RectBivariateSpline(gv, gu, n[..., 0])(pv, pu)
    yn = RectBivariateSpline(gv, gu, n[..., 1])(pv, pu)
    R = cam.R  # world→camera; a camera ray (xn, yn, 1) in world coordinates is Rᵀ·(xn, yn, 1)
    out = np.empty((h, w, 3))
    for k in range(3):
        out[..., k] = R[0, k] * xn + R[1, k] * yn + R[2, k]
    return out


# ------------------------------------------------------------------------------ the world
class CourtWorld:
    """Renders frames and their ground truth for one camera. Not thread-safe (one per camera)."""

    def __init__(self, config: SceneConfig) -> None:
        self.config = config
        self.camera: PinholeCamera = config.camera
        fl = config.flights
        self._flights: FlightSource = FlightList(list(fl)) if isinstance(fl, (list, tuple)) else fl
        L = np.asarray(config.light_dir, dtype=np.float64)
        self._light = L / np.linalg.norm(L)
        self._rng_static = np.random.default_rng([config.seed, 0xC0])
        self._static_cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._build_background()
        self._rad = self._rad0.copy()  # working radiance; dirty boxes are restored after each frame
        self._out = np.empty((self.camera.height, self.camera.width), np.int16)
        log_event(log, "court_world_ready", preset=config.preset, seed=config.seed,
                  width=self.camera.width, height=self.camera.height)

    # ---------------------------------------------------------------------- static background
    def _build_background(self) -> None:
        cfg, cam = self.config, self.camera
        h, w = cam.height, cam.width
        rays = _frame_rays(cam)
        c = cam.center_mm
        # distance along each ray to the court and to each wall; nearest positive wins
        with np.errstate(divide="ignore", invalid="ignore"):
            s_ground = np.where(rays[..., 2] < 0, -c[2] / rays[..., 2], np.inf)
        s_best = s_ground.copy()
        surface = np.zeros((h, w), np.int16)  # 0 ground, k>0 wall k-1, -1 sky
        for k, wall in enumerate(cfg.walls):
            ax = 0 if wall.axis == "x" else 1
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (wall.at_mm - c[ax]) / rays[..., ax]
            z = c[2] + s * rays[..., 2]
            ok = (s > 0) & (z >= 0) & (z <= wall.height_mm) & (s < s_best)
            s_best = np.where(ok, s, s_best)
            surface[ok] = k + 1
        surface[~np.isfinite(s_best)] = -1
        self._surface = surface
        hit = c + np.where(np.isfinite(s_best), s_best, 0.0)[..., None] * rays
        X = hit[..., 0]
        Y = hit[..., 1]
        ground = surface == 0
        self._ground_xy = np.stack([np.where(ground, X, np.nan), np.where(ground, Y, np.nan)], axis=-1).astype(np.float32)
        # pixel footprint on the court (mm per pixel along the gradient), for anti-aliasing
        # L1 norm of the gradient: the extent of a square pixel's footprint along X (resp. Y)
        gx = np.abs(np.gradient(X, axis=0)) + np.abs(np.gradient(X, axis=1)) + 1e-6
        gy = np.abs(np.gradient(Y, axis=0)) + np.abs(np.gradient(Y, axis=1)) + 1e-6
        gx = np.minimum(gx, 1e5)
        gy = np.minimum(gy, 1e5)
        foot = np.maximum(gx, gy)
        rng = self._rng_static
        # court albedo: multi-octave texture, finer octaves faded where a pixel covers them
        tex = np.zeros((h, w), np.float32)
        for scale_mm, amp in ((1200.0, 0.8), (260.0, 0.6), (60.0, 0.45), (15.0, 0.35)):
            fade = np.clip(1.5 - foot / scale_mm, 0.0, 1.0).astype(np.float32)
            tex += amp * fade * _value_noise(rng, (X / scale_mm).astype(np.float32), (Y / scale_mm).astype(np.float32))
        # The texture is Gaussian: at a strong texture its 3σ dips would make a negative albedo.
        albedo = cfg.court_albedo * np.maximum(1.0 + cfg.court_texture * tex, 0.05)
        paint = [PaintedRect(-_BIG, _BIG, -cfg.line_width_mm, 0.0, cfg.line_albedo), *cfg.lines]
        for r in paint:
            cov = _box_cover(X, gx, r.x0, r.x1) * _box_cover(Y, gy, r.y0, r.y1)
            # paint is smoother than the court but keeps a little texture
            albedo = albedo * (1 - cov) + cov * r.albedo * (1.0 + 0.3 * cfg.court_texture * tex)
        if cfg.board is not None:
            b = cfg.board
            bx = (X - b.origin_xy_mm[0]) / b.square_mm
            by = (Y - b.origin_xy_mm[1]) / b.square_mm
            inside = _box_cover(bx, gx / b.square_mm, 0, b.cols) * _box_cover(by, gy / b.square_mm, 0, b.rows)
            # anti-aliased square waves: +1 on even cells, −1 on odd, ramps at the edges
            sx = np.clip((0.5 - np.abs(np.mod(bx, 2.0) - 1.0)) * 2 * b.square_mm / gx, -1, 1)
            sy = np.clip((0.5 - np.abs(np.mod(by, 2.0) - 1.0)) * 2 * b.square_mm / gy, -1, 1)
            light = 0.5 + 0.5 * sx * sy
            board_alb = b.dark_albedo + (b.light_albedo - b.dark_albedo) * light
            albedo = albedo * (1 - inside) + inside * board_alb
        if cfg.patch_xy_mm is not None:
            d = np.hypot(X - cfg.patch_xy_mm[0], Y - cfg.patch_xy_mm[1])
            cov = np.clip((cfg.ball.radius_mm - d) / foot + 0.5, 0.0, 1.0)
            albedo = albedo * (1 - cov) + cov * cfg.patch_albedo
        # walls and sky
        for k, wall in enumerate(cfg.walls):
            m = surface == k + 1
            if m.any():
                along = Y if wall.axis == "x" else X
                wt = _value_noise(rng, (along[m] / 400.0).astype(np.float32)[None], (hit[..., 2][m] / 400.0).astype(np.float32)[None])[0]
                albedo[m] = wall.albedo * (1.0 + 0.15 * wt)
        albedo[surface == -1] = cfg.sky_albedo
        # lighting: ambient + direct·cosθ, with slow spatial variation
        Ld = self._light
        n_dot = np.full((h, w), Ld[2], np.float32)
        for k, wall in enumerate(cfg.walls):
            ax = 0 if wall.axis == "x" else 1
            facing = -np.sign(wall.at_mm - c[ax])  # the wall's normal points to the camera's side
            n_dot[surface == k + 1] = max(0.0, facing * Ld[ax])
        n_dot[surface == -1] = 0.5
        # Gaussian as well: kept above zero where a strong variation dips below −1
        var = np.maximum(1.0 + cfg.light_variation * _value_noise(rng, (X / 3000.0).astype(np.float32),
                                                                    (Y / 3000.0).astype(np.float32)), 0.05)
        direct = (1.0 - cfg.ambient) * np.maximum(n_dot, 0.0)
        illum = cfg.lighting * var * (cfg.ambient + direct)
        self._direct_frac = (direct / (cfg.ambient + direct + 1e-9)).astype(np.float32)
        self._rad0 = (albedo * illum).astype(np.float32)
        self._illum_ground = float(cfg.lighting * (cfg.ambient + (1.0 - cfg.ambient) * max(Ld[2], 0.0)))
        if cfg.resting_ball_xy_mm is not None:
            p = np.array([[cfg.resting_ball_xy_mm[0], cfg.resting_ball_xy_mm[1], cfg.ball.radius_mm]])
            self._rad = self._rad0  # draw straight into the static background
            self._draw_resting_ball(p[0])

    # ---------------------------------------------------------------------- static layers per exposure/gain
    def _static_layers(self, exposure_us: float, gain_db: float) -> tuple[np.ndarray, np.ndarray]:
        """Noiseless static frame (float32 DN) and, aligned with the noise bank, its noise fields
        (int16 sixteenths of a DN, clamped so that mean + noise never goes below 0: the sensor
        clips there anyway). Cached per (exposure, gain)."""
        key = (float(exposure_us), float(gain_db))
        hit = self._static_cache.get(key)
        if hit is None:
            cfg = self.config
            h, w = self.camera.height, self.camera.width
            s = self._rad0 * np.float32(exposure_us / 1000.0)
            g = np.float32(10.0 ** (gain_db / 20.0))
            mean = s * g
            if cfg.noise > 0:
                P = _NOISE_PAD
                half = P // 2
                std = (self._noise_std(s) * g * np.float32(_FIX)).astype(np.float32)
                std = cv2.copyMakeBorder(std, half, P - half, half, P - half, cv2.BORDER_REPLICATE)
                floor = cv2.erode(mean * np.float32(_FIX), np.ones((P + 1, P + 1), np.uint8))
                floor = cv2.copyMakeBorder(floor, half, P - half, half, P - half, cv2.BORDER_REPLICATE)
                bank = _noise_bank(h, w)
                fields = np.empty(bank.shape, np.int16)
                for k in range(_NOISE_FIELDS):
                    nz = np.maximum(np.rint(std * bank[k]), -floor)
                    fields[k] = np.clip(nz, -32000, 32000).astype(np.int16)
            else:
                fields = np.zeros((1, h + _NOISE_PAD, w + _NOISE_PAD), np.int16)
            if len(self._static_cache) >= 3:
                self._static_cache.pop(next(iter(self._static_cache)))
            mean16 = np.clip(np.rint(mean * np.float32(_FIX)), 0, 32000).astype(np.int16)
            hit = self._static_cache[key] = (mean16, fields)
        return hit

    def _noise_std(self, signal_dn: np.ndarray) -> np.ndarray:
        cfg = self.config
        return np.float32(cfg.noise) * np.sqrt(signal_dn / np.float32(cfg.e_per_dn) + np.float32(cfg.read_noise_dn**2))

    # ---------------------------------------------------------------------- flights
    def _flight_at(self, t_s: float) -> Flight | None:
        for f in self._flights.flights_between(t_s, t_s):
            if f.active(t_s):
                return f
        return None

    def flights_between(self, t0_s: float, t1_s: float) -> list[Flight]:
        return self._flights.flights_between(t0_s, t1_s)

    # ---------------------------------------------------------------------- rendering
    def render(self, t_ns: int, exposure_us: float | None = None, gain_db: float | None = None,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """One uint8 gray frame whose mid-exposure is at world time t_ns."""
        cfg = self.config
        exposure_us = cfg.exposure_us if exposure_us is None else float(exposure_us)
        gain_db = cfg.gain_db if gain_db is None else float(gain_db)
        rng = rng if rng is not None else np.random.default_rng([cfg.seed, int(t_ns) & 0x7FFFFFFF])
        h, w = self.camera.height, self.camera.width
        mean16, fields = self._static_layers(exposure_us, gain_db)
        out = self._out
        k = oy = ox = 0
        if cfg.noise > 0:
            k = int(rng.integers(_NOISE_FIELDS))
            oy, ox = (int(v) for v in rng.integers(0, _NOISE_PAD + 1, size=2))
            cv2.add(mean16, fields[k, oy:oy + h, ox:ox + w], dst=out)
        else:
            np.copyto(out, mean16)
        t_s = t_ns / 1e9
        dirty = self._draw_dynamic(t_s, exposure_us)
        if dirty:
            s_scale = np.float32(exposure_us / 1000.0)
            g = np.float32(10.0 ** (gain_db / 20.0))
            bank = _noise_bank(h, w) if cfg.noise > 0 else None
            for (y0, y1, x0, x1) in dirty:
                sig = self._rad[y0:y1, x0:x1] * s_scale
                val = sig * g
                if bank is not None:
                    val += self._noise_std(sig) * g * bank[k, oy + y0:oy + y1, ox + x0:ox + x1]
                out[y0:y1, x0:x1] = np.clip(np.rint(val * np.float32(_FIX)), 0, 32000).astype(np.int16)
            for (y0, y1, x0, x1) in dirty:
                self._rad[y0:y1, x0:x1] = self._rad0[y0:y1, x0:x1]
        return cv2.convertScaleAbs(out, alpha=1.0 / _FIX)  # rounds and saturates at 255; out ≥ 0

    def _draw_dynamic(self, t_s: float, exposure_us: float) -> list[Rect]:
        cfg = self.config
        dirty: list[Rect] = []
        flight = self._flight_at(t_s)
        ball_dist = np.inf
        if flight is not None:
            p = flight.position(t_s)
            if np.all(np.isfinite(p)):
                ball_dist = float(np.linalg.norm(p - self.camera.center_mm))
        # players behind the ball are drawn first, those in front after it
        front: list[tuple[float, Any]] = []
        for spec in cfg.players:
            limbs, hip = _limb_points(spec, t_s)
            d = float(np.linalg.norm(hip - self.camera.center_mm))
            if d < ball_dist:
                front.append((d, limbs))
            else:
                dirty += self._draw_player(limbs)
        if flight is not None:
            if cfg.shadows:
                r = self._draw_shadow(flight, t_s, exposure_us)
                if r:
                    dirty.append(r)
            r = self._draw_flight(flight, t_s, exposure_us)
            if r:
                dirty.append(r)
        for _, limbs in sorted(front, key=lambda x: -x[0]):
            dirty += self._draw_player(limbs)
        return dirty

    # ---------------------------------------------------------------------- ball
    def _substep_offsets_s(self, flight: Flight, t_s: float, exposure_us: float) -> np.ndarray:
        """Times (relative to mid-exposure) at which the ball is sampled to integrate the blur."""
        exp_s = exposure_us * 1e-6
        if not self.config.blur or exp_s <= 0:
            return np.zeros(1)
        ends = flight.position(np.array([t_s - exp_s / 2, t_s, t_s + exp_s / 2]))
        ok = np.all(np.isfinite(ends), axis=1)
        if ok.sum() < 2:
            return np.zeros(1)
        px = self.camera.project(ends[ok])
        travel = float(np.sum(np.linalg.norm(np.diff(px, axis=0), axis=1)))
        n = int(np.clip(np.ceil(travel / 0.3), 1, 96))
        return ((np.arange(n) + 0.5) / n - 0.5) * exp_s

    def _ball_rect(self, centers_mm: np.ndarray, margin_px: float = 2.0) -> Rect | None:
        cam = self.camera
        r = self.config.ball.radius_mm
        pc = cam.to_camera(centers_mm)
        if np.any(pc[:, 2] <= r * 1.5) or not np.all(cam.in_field(centers_mm)):
            return None  # outside the lens model's field the ball would fold back into the image
        px = cam.project(centers_mm)
        # off-axis the outline stretches radially by about 1 + tan²θ
        tan2 = ((pc[:, 0] ** 2 + pc[:, 1] ** 2) / pc[:, 2] ** 2).max()
        rad = cam.sphere_radius_px(centers_mm, r).max() * (1.0 + tan2) * 1.15 + margin_px
        x0 = int(np.floor(px[:, 0].min() - rad))
        x1 = int(np.ceil(px[:, 0].max() + rad)) + 1
        y0 = int(np.floor(px[:, 1].min() - rad))
        y1 = int(np.ceil(px[:, 1].max() + rad)) + 1
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, cam.width), min(y1, cam.height)
        if x1 <= x0 or y1 <= y0:
            return None
        return (y0, y1, x0, x1)

    def ball_layer(self, flight_pos: Callable[[np.ndarray], np.ndarray], times_s: np.ndarray, rect: Rect) -> tuple[np.ndarray, np.ndarray]:
        """Coverage α (h, w) and premultiplied radiance α·L of the ball in `rect`, averaged over
        the sample times `times_s` (n_sub, rows) (one time per row: rolling shutter)."""
        cfg, cam = self.config, self.camera
        y0, y1, x0, x1 = rect
        hh, ww = y1 - y0, x1 - x0
        # rays of a grid one pixel larger on each side, for the gradient of the outline function
        uu, vv = np.meshgrid(np.arange(x0 - 1, x1 + 1, dtype=np.float64), np.arange(y0 - 1, y1 + 1, dtype=np.float64))
        d = cam.rays_world(np.stack([uu.ravel(), vv.ravel()], axis=1)).reshape(hh + 2, ww + 2, 3)
        rows = np.clip(np.arange(y0 - 1, y1 + 1) - y0, 0, hh - 1)
        t = times_s[:, rows]  # (n_sub, hh+2)
        pos = flight_pos(t)  # (n_sub, hh+2, 3)
        C = pos - cam.center_mm  # ball centre relative to the camera centre
        r = cfg.ball.radius_mm
        dd = np.einsum("ijk,ijk->ij", d, d)  # |d|²
        dC = np.einsum("ijk,sik->sij", d, C)  # (n_sub, rows, cols)
        CC = np.einsum("sik,sik->si", C, C)[:, :, None]
        F = dC * dC - dd[None] * (CC - r * r)  # > 0 inside the outline
        gy, gx = np.gradient(F, axis=(1, 2))
        sd = F / (np.hypot(gx, gy) + 1e-30)  # signed distance to the outline in px (inside > 0)
        cov = np.clip(0.5 + sd, 0.0, 1.0)[:, 1:-1, 1:-1]
        alpha = cov.mean(axis=0)
        if cfg.shading:
            disc = np.maximum(dC * dC - dd[None] * (CC - r * r), 0.0)
            tt = (dC - np.sqrt(disc)) / dd[None]
            P = tt[..., None] * d[None] - C[:, :, None, :]  # surface point relative to the centre
            n = P / r
            lam = np.clip(n @ self._light, 0.0, 1.0)
            # a little light bounced up from the court fills the underside
            fill = 0.15 * np.clip(-n[..., 2], 0.0, 1.0)
            shade = cfg.ambient * (0.7 + 0.3 * np.clip(n[..., 2] * 0.5 + 0.5, 0, 1)) + (1 - cfg.ambient) * lam + fill
            L = cfg.ball_albedo * cfg.lighting * shade[:, 1:-1, 1:-1]
        else:
            L = np.full(cov.shape, cfg.ball_albedo * self._illum_ground)
        prem = (cov * L).mean(axis=0)
        return alpha, prem

    def _row_times(self, t_s: float, rect_rows: np.ndarray) -> np.ndarray:
        delay = self.config.row_delay_us * 1e-6
        return t_s + (rect_rows - (self.camera.height - 1) / 2.0) * delay

    def _ball_times(self, flight: Flight, t_s: float, exposure_us: float) -> tuple[Rect | None, np.ndarray | None, float]:
        """Bounding box and per-(substep, row) sample times of the ball's image in this frame."""
        t_c = t_s
        if self.config.row_delay_us:
            for _ in range(3):  # the row the ball is on decides when it is exposed
                p = flight.position(t_c)
                if not np.all(np.isfinite(p)):
                    return None, None, t_c
                v = self.camera.project(p[None])[0, 1]
                t_c = float(self._row_times(t_s, np.array([v]))[0])
        offs = self._substep_offsets_s(flight, t_c, exposure_us)
        span = offs if offs.size > 1 else np.zeros(1)
        pts = flight.position(t_c + np.concatenate([span, [span[0] - 1e-4, span[-1] + 1e-4]]))
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            return None, None, t_c
        margin = 2.0 + (abs(self.config.row_delay_us) * 1e-6 * 30000.0)  # rows vary in time a little
        rect = self._ball_rect(pts, margin)
        if rect is None:
            return None, None, t_c
        rows = np.arange(rect[0], rect[1])
        times = self._row_times(t_s, rows)[None, :] + offs[:, None]
        return rect, times, t_c

    def _draw_flight(self, flight: Flight, t_s: float, exposure_us: float) -> Rect | None:
        rect, times, _ = self._ball_times(flight, t_s, exposure_us)
        if rect is None:
            return None

        def pos(t: np.ndarray) -> np.ndarray:
            p = flight.position(t)
            return np.where(np.isfinite(p), p, 1e9)  # outside the flight: far away, covers nothing

        alpha, prem = self.ball_layer(pos, times, rect)
        y0, y1, x0, x1 = rect
        reg = self._rad[y0:y1, x0:x1]
        reg *= (1.0 - alpha).astype(np.float32)
        reg += prem.astype(np.float32)
        return rect

    def _draw_resting_ball(self, fixed: np.ndarray) -> None:
        rect = self._ball_rect(fixed[None], 2.0)
        if rect is None:
            return
        times = np.zeros((1, rect[1] - rect[0]))
        if self.config.shadows:
            self._shadow_into(np.array([fixed]), 1.0)
        alpha, prem = self.ball_layer(lambda t: np.broadcast_to(fixed, t.shape + (3,)), times, rect)
        y0, y1, x0, x1 = rect
        reg = self._rad[y0:y1, x0:x1]
        reg *= (1.0 - alpha).astype(np.float32)
        reg += prem.astype(np.float32)

    # ---------------------------------------------------------------------- shadow
    def _draw_shadow(self, flight: Flight, t_s: float, exposure_us: float) -> Rect | None:
        offs = self._substep_offsets_s(flight, t_s, exposure_us)
        if offs.size > 8:  # a soft shadow needs fewer samples than the ball: 8 spread as evenly
            # (every k-th of the ball's samples was not centred on mid-exposure: the shadow lagged
            # the ball by up to half a sample step, ~0.45 px on a fast ball)
            offs = ((np.arange(8) + 0.5) / 8 - 0.5) * exposure_us * 1e-6
        pts = flight.position(t_s + offs)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            return None
        return self._shadow_into(pts, 1.0)

    def _shadow_into(self, centers: np.ndarray, strength: float) -> Rect | None:
        L = self._light
        r = self.config.ball.radius_mm
        # footprint: the ball's centre carried along the light onto the court, ± an ellipse radius
        foot = centers[:, :2] - L[None, :2] * (centers[:, 2:3] / L[2])
        ext = r / L[2] + 0.05 * centers[:, 2].max()
        corners = np.concatenate([foot + np.array(s) * ext for s in ((-1, -1), (1, -1), (-1, 1), (1, 1))])
        pts3 = np.concatenate([corners, np.zeros((len(corners), 1))], axis=1)
        pc = self.camera.to_camera(pts3)
        if np.any(pc[:, 2] <= 1.0):
            return None
        px = self.camera.project(pts3)
        cam = self.camera
        x0 = max(int(np.floor(px[:, 0].min())) - 1, 0)
        x1 = min(int(np.ceil(px[:, 0].max())) + 2, cam.width)
        y0 = max(int(np.floor(px[:, 1].min())) - 1, 0)
        y1 = min(int(np.ceil(px[:, 1].max())) + 2, cam.height)
        if x1 <= x0 or y1 <= y0:
            return None
        g = self._ground_xy[y0:y1, x0:x1].astype(np.float64)  # (h, w, 2), NaN off the court
        shade = np.zeros(g.shape[:2])
        for c in centers:
            rel = np.concatenate([c[None, None, :2] - g, np.full(g.shape[:2] + (1,), c[2])], axis=-1)
            along = rel @ L
            perp = np.sqrt(np.maximum(np.einsum("ijk,ijk->ij", rel, rel) - along * along, 0.0))
            pen = 0.1 * r + 0.03 * c[2]  # soft edge grows with height (the light has a size)
            s = np.clip((r - perp) / pen + 0.5, 0.0, 1.0) * (along > 0)
            shade += np.nan_to_num(s)
        shade /= len(centers)
        if not shade.any():
            return None
        reg = self._rad[y0:y1, x0:x1]
        reg *= (1.0 - strength * shade * self._direct_frac[y0:y1, x0:x1]).astype(np.float32)
        return (y0, y1, x0, x1)

    # ---------------------------------------------------------------------- players
    def _player_layer(self, limbs, shaded: bool = True) -> tuple[Rect, np.ndarray, np.ndarray | None] | None:
        """(box, coverage, premultiplied shade) of a player's limbs in the image; the shade only
        where `shaded` (None otherwise)."""
        cam = self.camera
        ends = np.array([p for limb in limbs for p in (limb[0], limb[1])])
        pc = cam.to_camera(ends)
        if np.any(pc[:, 2] <= 100.0):
            return None
        px = cam.project(ends)
        radii_px = np.array([limb[2] for limb in limbs for _ in (0, 1)]) * cam.focal_px / pc[:, 2]
        pad = radii_px.max() + 2
        x0 = max(int(np.floor(px[:, 0].min() - pad)), 0)
        x1 = min(int(np.ceil(px[:, 0].max() + pad)) + 1, cam.width)
        y0 = max(int(np.floor(px[:, 1].min() - pad)), 0)
        y1 = min(int(np.ceil(px[:, 1].max() + pad)) + 1, cam.height)
        if x1 <= x0 or y1 <= y0:
            return None
        hh, ww = y1 - y0, x1 - x0
        # Drawing anti-aliased on black gives coverage (mask) and premultiplied shade (shade) at once;
        # later limbs blend over earlier ones.
        mask = np.zeros((hh, ww), np.uint8)
        shade = np.zeros((hh, ww), np.uint8) if shaded else None  # a shadow needs the coverage only
        shift = 4
        sc = float(1 << shift)
        off = np.array([x0, y0], dtype=np.float64)
        # every limb's integer geometry at once (numpy rounds half to even, as round() does): the
        # per-limb Python arithmetic cost as much as the drawing
        fixed = np.round((px - off) * sc).astype(np.int64).reshape(-1, 2, 2).tolist()  # (limb, end, xy)
        rr = 0.5 * (radii_px[0::2] + radii_px[1::2])
        radius_fx = np.round(rr * sc).astype(np.int64).tolist()
        thick = np.maximum(1, np.round(2 * rr).astype(np.int64)).tolist()
        alb = np.array([limb[3] for limb in limbs], dtype=np.float64)
        tint = 0.85 + 0.075 * ((np.arange(len(limbs)) * 7) % 3)
        greys = np.round(255 * np.minimum(1.0, alb * tint)).astype(np.int64).tolist()
        for (pa, pb), r_fx, th, grey in zip(fixed, radius_fx, thick, greys):
            pa, pb = tuple(pa), tuple(pb)
            for img, val in ((mask, 255), (shade, grey)):
                if img is None:
                    continue
                if pa == pb:
                    cv2.circle(img, pa, r_fx, val, -1, cv2.LINE_AA, shift)
                else:
                    cv2.line(img, pa, pb, val, th, cv2.LINE_AA, shift)
        alpha = mask.astype(np.float32) * np.float32(1 / 255)
        prem = None if shade is None else shade.astype(np.float32) * np.float32(self._illum_ground / 255)
        return (y0, y1, x0, x1), alpha, prem

    def _draw_player_shadow(self, limbs) -> Rect | None:
        """The player's limbs carried along the light onto the court, as a soft dark shape."""
        L = self._light
        flat = [(p0 - L * (p0[2] / L[2]), p1 - L * (p1[2] / L[2]), rad, 0.0) for p0, p1, rad, _ in limbs]
        for a, b, _, _ in flat:
            a[2] = b[2] = 0.0
        lay = self._player_layer(flat, shaded=False)
        if lay is None:
            return None
        (y0, y1, x0, x1), alpha, _ = lay
        alpha = cv2.GaussianBlur(alpha, (0, 0), 1.5)
        reg = self._rad[y0:y1, x0:x1]
        reg *= 1.0 - 0.9 * alpha * self._direct_frac[y0:y1, x0:x1]
        return (y0, y1, x0, x1)

    def _draw_player(self, limbs) -> list[Rect]:
        """Draw a player (and its shadow); returns the boxes it changed."""
        shadow = self._draw_player_shadow(limbs) if self.config.shadows else None
        out = [shadow] if shadow else []
        lay = self._player_layer(limbs)
        if lay is None:
            return out
        (y0, y1, x0, x1), alpha, prem = lay
        assert prem is not None
        reg = self._rad[y0:y1, x0:x1]
        reg *= 1.0 - alpha
        reg += prem
        return out + [(y0, y1, x0, x1)]

    # ---------------------------------------------------------------------- truth
    def frame_truth(self, t_ns: int, exposure_us: float | None = None, gain_db: float | None = None) -> FrameTruth:
        cfg, cam = self.config, self.camera
        exposure_us = cfg.exposure_us if exposure_us is None else float(exposure_us)
        gain_db = cfg.gain_db if gain_db is None else float(gain_db)
        t_s = t_ns / 1e9
        flight = self._flight_at(t_s)
        p = flight.position(t_s) if flight is not None else None
        if p is None or not np.all(np.isfinite(p)):
            return FrameTruth(int(t_ns), None, None, None, False, False, exposure_us, gain_db)
        pc = cam.to_camera(p[None])[0]
        if pc[2] <= cfg.ball.radius_mm:
            return FrameTruth(int(t_ns), tuple(p), None, None, False, False, exposure_us, gain_db)
        uv = cam.project(p[None])[0]
        rad = float(cam.sphere_radius_px(p[None], cfg.ball.radius_mm)[0])
        visible = bool(0 <= uv[0] <= cam.width - 1 and 0 <= uv[1] <= cam.height - 1) and bool(cam.in_field(p[None])[0])
        occluded = visible and self._occluded(p, uv, rad, t_s)
        return FrameTruth(int(t_ns), (float(p[0]), float(p[1]), float(p[2])), (float(uv[0]), float(uv[1])), rad,
                          visible, occluded, exposure_us, gain_db)

    def _occluded(self, p: np.ndarray, uv: np.ndarray, rad_px: float, t_s: float) -> bool:
        """More than half of the ball's disc hidden behind a nearer player."""
        d_ball = float(np.linalg.norm(p - self.camera.center_mm))
        for spec in self.config.players:
            limbs, hip = _limb_points(spec, t_s)
            if np.linalg.norm(hip - self.camera.center_mm) >= d_ball:
                continue
            lay = self._player_layer(limbs)
            if lay is None:
                continue
            (y0, y1, x0, x1), alpha, _ = lay
            yy, xx = np.mgrid[y0:y1, x0:x1]
            disc = (xx - uv[0]) ** 2 + (yy - uv[1]) ** 2 <= max(rad_px, 0.7) ** 2
            if disc.any() and float(alpha[disc].mean()) > 0.5:
                return True
        return False

    def bounces(self, t0_ns: int | None = None, t1_ns: int | None = None) -> list[BounceTruth]:
        """Every court contact of the ball (optionally within [t0_ns, t1_ns])."""
        if self._flights.infinite and t1_ns is None:
            raise UsageError("this world's rally never ends", hint="pass t1_ns to bounces()")
        t0 = -np.inf if t0_ns is None else t0_ns / 1e9
        t1 = np.inf if t1_ns is None else t1_ns / 1e9
        out: list[BounceTruth] = []
        seen: set[int] = set()
        for f in self._flights.flights_between(max(t0, -1e9), min(t1, 1e9)):
            for b in f.bounces:
                tn = int(round(b.t_s * 1e9))
                if t0 <= b.t_s <= t1 and tn not in seen:
                    seen.add(tn)
                    out.append(BounceTruth(tn, float(b.x_mm), float(b.y_mm), float(b.y_mm)))
        return sorted(out, key=lambda b: b.t_ns)

    # ---------------------------------------------------------------------- calibration marks
    def mark_points(self) -> list[tuple[float, float, str]]:
        """Court points an operator can click: corners of the painted lines and board corners."""
        cfg = self.config
        rects = [PaintedRect(-_BIG, _BIG, -cfg.line_width_mm, 0.0), *cfg.lines]
        cand: set[tuple[float, float]] = set()
        for a in rects:
            for x in (a.x0, a.x1):
                for y in (a.y0, a.y1):
                    cand.add((x, y))
            for b in rects:
                for x in (a.x0, a.x1):
                    for y in (b.y0, b.y1):
                        cand.add((x, y))

        def covered(x: float, y: float) -> bool:
            return any(r.x0 <= x <= r.x1 and r.y0 <= y <= r.y1 for r in rects)

        pts: list[tuple[float, float, str]] = []
        e = 1e-3
        for x, y in sorted(cand):
            if abs(x) >= _BIG or abs(y) >= _BIG:
                continue
            q = [covered(x + sx * e, y + sy * e) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
            n = sum(q)
            if n in (1, 3) or (n == 2 and q[0] == q[2]):
                pts.append((x, y, "line_corner"))
        if cfg.board is not None:
            pts += [(float(x), float(y), "board_corner") for x, y in cfg.board.inner_corners()]
        return pts

    def marks(self, noise_px: float = 0.0, rng: np.random.Generator | None = None,
              include_intrinsics: bool = False) -> dict[str, Any]:
        """marks.json content: visible court marks with their true (optionally noisy) pixels."""
        cam = self.camera
        rng = rng if rng is not None else np.random.default_rng(self.config.seed)
        pts = self.mark_points()
        out: list[dict[str, Any]] = []
        if pts:
            xyz = np.array([[x, y, 0.0] for x, y, _ in pts])
            # in_field: far off axis the lens polynomial folds points back into the image; a real
            # lens never shows them, and an installer could not click them
            valid = cam.in_field(xyz)
            uv = cam.project(xyz)
            for (x, y, kind), ok, (u, v) in zip(pts, valid, uv):
                if not ok or not (2 <= u <= cam.width - 3 and 2 <= v <= cam.height - 3):
                    continue
                if self._surface[int(round(v)), int(round(u))] != 0:
                    continue  # hidden behind a wall
                if noise_px > 0:
                    u, v = u + rng.normal(0, noise_px), v + rng.normal(0, noise_px)
                out.append({"court_mm": [float(x), float(y)], "image_px": [float(u), float(v)], "kind": kind})
        doc: dict[str, Any] = {"image_size": [cam.width, cam.height], "marks": out}
        if include_intrinsics:
            doc["intrinsics"] = {"K": cam.K.tolist(), "dist": cam.dist.tolist()}
        return doc

    # ---------------------------------------------------------------------- misc
    def background(self, exposure_us: float | None = None, gain_db: float | None = None) -> np.ndarray:
        """The noiseless static background as uint8 (what a frame with nothing moving looks like)."""
        cfg = self.config
        mean16, _ = self._static_layers(cfg.exposure_us if exposure_us is None else exposure_us,
                                        cfg.gain_db if gain_db is None else gain_db)
        return cv2.convertScaleAbs(mean16, alpha=1.0 / _FIX)

    def truth_header(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "preset": cfg.preset,
            "seed": cfg.seed,
            "fps": cfg.fps,
            "camera": self.camera.to_dict(),
            "ball": {"diameter_mm": cfg.ball.diameter_mm},
            "line": {"width_mm": cfg.line_width_mm},
        }


def frame_times_ns(fps: float, n: int, t0_ns: int = 0) -> list[int]:
    """Mid-exposure times of n frames at fps starting at t0_ns (exact integer ns)."""
    return [int(t0_ns + round(i * 1e9 / fps)) for i in range(n)]
