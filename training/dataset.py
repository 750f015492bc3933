"""Training and evaluation samples for the ball detector, rendered from the synthetic court world.

Each scene draws a court, lighting, camera, ball and distractors at random (wide variation: court
albedo and texture, light direction and strength, exposure, gain, noise, ball size and albedo,
players walking across the line, a bright patch, a second ball lying still), renders a short clip
of consecutive frames around a bounce, and on a share of the scenes round-trips the clip through
libx264 at the recorder's settings (real H.264 artefacts, not a JPEG-like imitation). Crops are cut
where the detector would look (its motion proposals) plus jittered crops on the ball, so the
negatives are the hard ones the product meets: limbs, shoes, shadows, compression noise.
"""

from __future__ import annotations

import io
import os
import sys
import time
from dataclasses import dataclass

import av
import numpy as np

from appliance.analysis.detector import CROP, STRIDE, DetectorParams, crop_stack, propose
from hw_mocks.camera_model import PinholeCamera
from hw_mocks.physics import BallParams, Flight
from hw_mocks.scene import CourtWorld, PlayerSpec, SceneConfig

FPS = 50.0


@dataclass
class Clip:
    frames: list[np.ndarray]  # uint8 (h, w)
    centers: list[tuple[float, float] | None]  # truth centre of a visible, unoccluded ball
    radii: list[float | None]
    blur_px: list[float]  # the ball's travel during the exposure
    distance_mm: list[float]  # camera to ball
    h264: bool
    seed: int
    exposure_us: float = 0.0  # of every frame
    K: np.ndarray | None = None  # the camera's intrinsic matrix (as a calibration would give it)


SHORT_EXPOSURES_US = (100.0, 250.0, 250.0, 500.0)  # frozen balls: the fine-tune's (short-shutter) scenes


def short_shutter_options(seed: int) -> dict[str, object]:
    """A preset scene's shutter (0.1-0.5 ms) and gain (0-12 dB) for the fine-tune, with the light
    raised so that the court is as grey as the preset's own 2 ms at 6 dB (45-60 DN)."""
    rng = np.random.default_rng([seed, 0x5407])
    exposure_us = float(rng.choice(SHORT_EXPOSURES_US))
    gain_db = float(rng.uniform(0.0, 12.0))
    lighting = float(rng.uniform(45.0, 60.0)) * 2000.0 / exposure_us * 10 ** ((6.0 - gain_db) / 20)
    return {"exposure_us": exposure_us, "gain_db": gain_db, "lighting": lighting}


def random_scene(seed: int, width: int = 1280, height: int = 720, short_shutter: bool = False) -> tuple[SceneConfig, float]:
    """A random scene and the time (s) of its bounce (`short_shutter`: 0.1-0.5 ms exposures, 0-12 dB)."""
    rng = np.random.default_rng([seed, 0xBA11])
    cam_h = rng.uniform(2000, 4200)
    cam_x = -rng.uniform(1500, 4500)
    cam_y = rng.uniform(-1500, 1500)
    target = (rng.uniform(3000, 6000), rng.uniform(-400, 400), 0.0)
    focal = rng.uniform(0.62, 1.05) * width
    dist = np.array([rng.uniform(-0.15, 0.05), rng.uniform(-0.05, 0.05), 0, 0, 0]) if rng.random() < 0.5 else None
    cam = PinholeCamera.look_at((cam_x, cam_y, cam_h), target, focal, width, height, dist=dist)
    ball = BallParams(diameter_mm=rng.uniform(40, 75), restitution=rng.uniform(0.45, 0.75), drag_k=rng.choice([0.0, 1.5e-5]))
    t_c = 1.0
    speed = rng.uniform(4000, 25000)
    heading = rng.uniform(-0.6, 0.6) + (np.pi if rng.random() < 0.4 else 0.0)
    vin = (speed * np.cos(heading), speed * np.sin(heading) * 0.5, -rng.uniform(1500, 8000))
    contact = (rng.uniform(500, 9000), rng.uniform(-300, 300))
    flight = Flight.through_bounce(contact, t_c, vin, params=ball, t_start_s=t_c - 0.8, t_end_s=t_c + 0.8)
    players: list[PlayerSpec] = []
    for k in range(int(rng.choice([0, 0, 1, 2, 3]))):
        y = rng.uniform(-2500, 2500)
        x = rng.uniform(500, 8000)
        players.append(PlayerSpec((x, y), (x + rng.uniform(-3000, 3000), y + rng.uniform(-2000, 2000)),
                                  speed_mm_s=rng.uniform(500, 4000), height_mm=rng.uniform(1550, 1950),
                                  shirt_albedo=rng.uniform(0.1, 0.95), trousers_albedo=rng.uniform(0.05, 0.9),
                                  phase_s=rng.uniform(0, 5)))
    exposure_us = float(rng.choice(SHORT_EXPOSURES_US if short_shutter else [500, 1000, 2000, 2000, 4000, 8000]))
    gain_db = float(rng.uniform(0, 12 if short_shutter else 18))
    court_albedo = float(rng.uniform(0.15, 0.5))
    # Court grey level 45..140 DN whatever the exposure and gain: the camera is set up by a person.
    lighting = float(rng.uniform(45, 140)) / (court_albedo * exposure_us / 1000.0 * 10 ** (gain_db / 20))
    cfg = SceneConfig(
        camera=cam,
        fps=FPS,
        exposure_us=exposure_us,
        gain_db=gain_db,
        seed=int(seed),
        preset="training",
        court_albedo=court_albedo,
        court_texture=float(rng.uniform(0.02, 0.3)),
        line_width_mm=float(rng.choice([50.0, 50.0, 80.0])),
        line_albedo=float(min(rng.uniform(0.55, 0.95), 2.6 * court_albedo)),
        lighting=lighting,
        ambient=float(rng.uniform(0.3, 0.85)),
        light_dir=(float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), 1.0),
        light_variation=float(rng.uniform(0.0, 0.3)),
        ball=ball,
        ball_albedo=float(rng.uniform(0.45, 0.95)),
        flights=[flight],
        players=tuple(players),
        patch_xy_mm=(float(rng.uniform(500, 8000)), float(rng.uniform(-800, 800))) if rng.random() < 0.3 else None,
        resting_ball_xy_mm=(float(rng.uniform(500, 8000)), float(rng.uniform(-800, 800))) if rng.random() < 0.3 else None,
        noise=float(rng.uniform(0.5, 2.0)),
    )
    return cfg, t_c


def recorder_x264_options(crf: int | None = None) -> dict[str, str]:
    """The recorder's own libx264 options (appliance/recording/writer.py), optionally at another CRF."""
    from appliance.recording.writer import EncoderSettings

    enc = EncoderSettings() if crf is None else EncoderSettings(crf=int(crf))
    return enc.x264_options(FPS)


def h264_roundtrip(frames: list[np.ndarray], crf: int = 18, preset: str = "veryfast",
                   options: dict[str, str] | None = None) -> list[np.ndarray]:
    """Encode grey frames with libx264 into MPEG-TS in memory and decode them. `options` (e.g.
    recorder_x264_options()) replaces preset/crf when given."""
    h, w = frames[0].shape
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mpegts") as out:
        st = out.add_stream("libx264", rate=int(FPS))
        st.width, st.height, st.pix_fmt = w, h, "yuv420p"
        st.codec_context.options = dict(options) if options else {"preset": preset, "crf": str(crf)}
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.repeat(f[:, :, None], 3, axis=2), format="rgb24")
            for pkt in st.encode(vf.reformat(format="yuv420p")):
                out.mux(pkt)
        for pkt in st.encode(None):
            out.mux(pkt)
    buf.seek(0)
    decoded: list[np.ndarray] = []
    with av.open(buf, format="mpegts") as inp:
        for fr in inp.decode(video=0):
            decoded.append(fr.to_ndarray(format="gray").copy())
    return decoded


def render_clip(seed: int, n_frames: int = 12, h264_share: float = 0.5, width: int = 1280, height: int = 720,
                preset: str | None = None, encoder: dict[str, str] | None = None,
                world_options: dict[str, object] | None = None, short_shutter: bool = False) -> Clip:
    """A clip of a random scene, or of the product's own `preset` world ("begira", "rally").
    `encoder`: libx264 options for the H.264 round trip (default: a random rough setting);
    `world_options`: make_world keywords for a preset (camera, width, height, …);
    `short_shutter`: a random scene at 0.1-0.5 ms (a preset's short shutter goes in world_options)."""
    rng = np.random.default_rng([seed, 0xC11B])
    if preset is None:
        cfg, t_c = random_scene(seed, width, height, short_shutter=short_shutter)
        world = CourtWorld(cfg)
    else:
        from hw_mocks.presets import make_world

        opts = dict(world_options or {})
        if preset == "begira":
            opts.setdefault("seen_s", 0.2)
        world = make_world(preset, int(seed), **opts)
        cfg = world.config
        t_c = world.bounces(0, int(6e9))[0].t_ns / 1e9
    flight_at = world._flight_at  # the flight in the air at a time (rally: one of many)
    t0 = t_c + rng.uniform(-0.3, 0.3 - n_frames / FPS)
    times = [int(round((t0 + k / FPS) * 1e9)) for k in range(n_frames)]
    frames = [world.render(t) for t in times]
    centers: list[tuple[float, float] | None] = []
    radii: list[float | None] = []
    blur: list[float] = []
    dist: list[float] = []
    exp_s = cfg.exposure_us * 1e-6
    for t in times:
        tr = world.frame_truth(t)
        ok = tr.visible and not tr.occluded and tr.center_px is not None
        centers.append(tr.center_px if ok else None)
        radii.append(tr.radius_px if ok else None)
        fl = flight_at(t / 1e9)
        if tr.center_mm is not None and ok and fl is not None:
            ends = fl.position(np.array([t / 1e9 - exp_s / 2, t / 1e9 + exp_s / 2]))
            px = cfg.camera.project(ends)
            blur.append(float(np.linalg.norm(px[1] - px[0])) if np.all(np.isfinite(px)) else 0.0)
            dist.append(float(np.linalg.norm(np.array(tr.center_mm) - cfg.camera.center_mm)))
        else:
            blur.append(0.0)
            dist.append(0.0)
    h264 = bool(rng.random() < h264_share)
    if h264:  # the recorder's defaults (ultrafast, CRF 20) and rougher settings
        crf, x264_preset = int(rng.choice([18, 20, 20, 23, 28])), str(rng.choice(["ultrafast", "veryfast"]))
        frames = h264_roundtrip(frames, crf=crf, preset=x264_preset, options=encoder)
    return Clip(frames, centers, radii, blur, dist, h264, seed, float(cfg.exposure_us), np.asarray(cfg.camera.K, float))


def heat_target(cx: float, cy: float, sigma_cells: float = 0.8) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """Gaussian heatmap (G, G), offset (2, G, G) and the positive cell for a centre at crop coords."""
    g = CROP // STRIDE
    heat = np.zeros((g, g), np.float32)
    off = np.zeros((2, g, g), np.float32)
    qx, qy = (cx + 0.5) / STRIDE, (cy + 0.5) / STRIDE  # in cells
    gx, gy = int(np.floor(qx)), int(np.floor(qy))
    if not (0 <= gx < g and 0 <= gy < g):
        return heat, off, None
    ys, xs = np.mgrid[0:g, 0:g]
    heat[:] = np.exp(-((xs + 0.5 - qx) ** 2 + (ys + 0.5 - qy) ** 2) / (2 * sigma_cells**2))
    heat[gy, gx] = 1.0
    off[0, gy, gx] = qx - gx
    off[1, gy, gx] = qy - gy
    return heat, off, (gy, gx)


def clip_samples(clip: Clip, rng: np.random.Generator, jitter_pos: int = 2, n_random: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Crops (N,3,C,C) uint8, heatmaps (N,G,G), offsets (N,2,G,G), positive mask (N,G,G)."""
    frames = clip.frames
    h, w = frames[0].shape
    props = propose(frames, (0, 0, w, h), DetectorParams())
    X, H, O, M = [], [], [], []
    for i in range(1, len(frames) - 1):
        origins: list[tuple[int, int]] = []
        for u, v in props[i]:
            origins.append((int(round(u)) - CROP // 2, int(round(v)) - CROP // 2))
        c = clip.centers[i]
        if c is not None:
            for _ in range(jitter_pos):
                j = rng.integers(-14, 15, size=2)
                origins.append((int(round(c[0])) - CROP // 2 + int(j[0]), int(round(c[1])) - CROP // 2 + int(j[1])))
        for _ in range(n_random):
            origins.append((int(rng.integers(0, w - CROP)), int(rng.integers(0, h - CROP))))
        for ox, oy in origins:
            X.append(crop_stack(frames, i, ox, oy).astype(np.uint8))
            if c is not None:
                heat, off, cell = heat_target(c[0] - ox, c[1] - oy)
            else:
                heat, off, cell = heat_target(-100, -100)
            mask = np.zeros_like(heat)
            if cell is not None:
                mask[cell] = 1.0
            H.append(heat)
            O.append(off)
            M.append(mask)
    if not X:
        g = CROP // STRIDE
        return (np.zeros((0, 3, CROP, CROP), np.uint8), np.zeros((0, g, g), np.float32),
                np.zeros((0, 2, g, g), np.float32), np.zeros((0, g, g), np.float32))
    return np.stack(X), np.stack(H), np.stack(O), np.stack(M)


# Half the scenes are the product's own preset worlds: paper 001's set-up, the rally at 720p, and
# the two views of the daemon's mock cameras at 640×360 (balls of 1.5–3 px crossing lines and
# their own shadows at the bounce, which v4 had never seen and lost there). Scene seeds are
# 0..clips−1: rally seeds are 4, 6, 7 mod 8, never the e2e rally's seed 2; begira seeds stay below
# the accuracy bench's 1000 while clips ≤ 1000; evaluation uses seeds ≥ 1 000 000.
SCENE_CYCLE: tuple[tuple[str | None, dict[str, object] | None], ...] = (
    (None, None), (None, None), ("begira", None), (None, None),
    ("rally", {"camera": "a", "width": 640, "height": 360}), (None, None), ("rally", None),
    ("rally", {"camera": "b", "width": 640, "height": 360}),
)


# The fine-tune's own scenes start here: new seeds, begira's still below the accuracy bench's 1000.
SHORT_SEED0 = 500


def cycle_clip(seed: int, k: int, short: bool, n_frames: int) -> Clip:
    """The k-th scene of SCENE_CYCLE rendered at `seed` (`short`: at 0.1-0.5 ms, the preset's
    short_shutter_options or the random scene's short exposures)."""
    preset, options = SCENE_CYCLE[k % len(SCENE_CYCLE)]
    if short and preset is not None:
        options = {**(options or {}), **short_shutter_options(seed)}
    return render_clip(seed, n_frames=n_frames, preset=preset, world_options=options, short_shutter=short)


def build_dataset(n_clips: int, seed0: int = 0, cache: str | None = None, n_frames: int = 12,
                  n_short: int = 0) -> dict[str, np.ndarray]:
    """Crops of n_clips scenes of SCENE_CYCLE (seeds seed0..), then of n_short short-shutter scenes
    of the same cycle (seeds SHORT_SEED0..)."""
    # The cache remembers what it was rendered from: another recipe (clip counts, frames, seeds)
    # renders afresh instead of training on the old samples.
    recipe = np.array([n_clips, seed0, n_frames, n_short, SHORT_SEED0], dtype=np.int64)
    if cache and os.path.isfile(cache):
        with np.load(cache) as z:
            if "recipe" in z.files and np.array_equal(z["recipe"], recipe):
                return {k: z[k] for k in z.files if k != "recipe"}
        print(f"{cache} holds samples of another recipe: rendering them again", file=sys.stderr)
    rng = np.random.default_rng(seed0)
    parts: dict[str, list[np.ndarray]] = {"x": [], "heat": [], "off": [], "mask": []}
    t0 = time.perf_counter()
    jobs = [(seed0 + k, k, False) for k in range(n_clips)] + [(SHORT_SEED0 + k, k, True) for k in range(n_short)]
    for done, (seed, k, short) in enumerate(jobs):
        clip = cycle_clip(seed, k, short, n_frames)
        x, heat, off, mask = clip_samples(clip, rng, jitter_pos=3)
        for name, a in zip(("x", "heat", "off", "mask"), (x, heat, off, mask)):
            parts[name].append(a)
        if (done + 1) % 50 == 0:
            print(f"rendered {done + 1}/{len(jobs)} clips in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    data = {k: np.concatenate(v) for k, v in parts.items()}
    if cache:
        np.savez_compressed(cache, recipe=recipe, **data)
    return data
