"""Training samples for the centre network: full-resolution patches around the ball, rendered from
the synthetic court world, with the ball's exact sub-pixel centre.

The detector network finds the ball to within about half a pixel (its offsets are regressed from
features at a quarter of the resolution); the centre network (training/centre_model.py) looks again
at a PATCH×PATCH cut of the three frames at full resolution around that hit. A sample is such a cut
placed as the detector would place it: at the rounded hit, which lies up to JITTER_PX from the
truth, so the net learns to find the centre from anywhere within that reach. The scenes are the
detector's (training.dataset: the random half and the product's own presets, half of them
round-tripped through libx264), and as many again shot at 0.1-0.5 ms, where the ball is frozen and
its shading, not its streak, decides where its centre lies.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import time
from typing import Sequence

import numpy as np

from appliance.analysis.centre import PATCH, patch_origin, patch_stack
from training.dataset import SHORT_SEED0, cycle_clip

JITTER_PX = 2.0  # the detector's hit within this of the truth (its RMSE is ~0.5 px, its worst ~2 px)
FIELDS = ("x", "target")  # the cut, and the true centre in its pixels


def clip_patches(seed: int, k: int, short: bool, n_frames: int, per_frame: int) -> dict[str, np.ndarray]:
    """The patches of one scene: `per_frame` jittered cuts around each visible ball."""
    clip = cycle_clip(seed, k, short, n_frames)
    rng = np.random.default_rng([seed, 0xCE27, int(short)])
    out: dict[str, list] = {f: [] for f in FIELDS}
    for i in range(1, len(clip.frames) - 1):
        c = clip.centers[i]
        if c is None:
            continue
        for _ in range(per_frame):
            hit = np.asarray(c, float) + rng.uniform(-JITTER_PX, JITTER_PX, 2)
            ox, oy = patch_origin(float(hit[0]), float(hit[1]))
            out["x"].append(patch_stack(clip.frames, i, ox, oy))
            out["target"].append((c[0] - ox, c[1] - oy))
    if not out["x"]:
        return {"x": np.zeros((0, 3, PATCH, PATCH), np.uint8), "target": np.zeros((0, 2), np.float32)}
    return {"x": np.stack(out["x"]).astype(np.uint8), "target": np.asarray(out["target"], np.float32)}


def _job(args: tuple[int, int, bool, int, int]) -> dict[str, np.ndarray]:
    return clip_patches(*args)


def build_patches(n_clips: int, n_short: int, n_frames: int = 24, per_frame: int = 3, seed0: int = 0,
                  processes: int = 0, cache: str | None = None) -> dict[str, np.ndarray]:
    """Patches of n_clips scenes of the detector's cycle (seeds seed0..) and n_short short-shutter
    ones (seeds SHORT_SEED0..), rendered on `processes` cores (0: all)."""
    recipe = np.array([n_clips, n_short, n_frames, per_frame, seed0, SHORT_SEED0, PATCH], np.int64)
    if cache and os.path.isfile(cache):
        with np.load(cache) as z:
            if "recipe" in z.files and np.array_equal(z["recipe"], recipe):
                return {k: z[k] for k in FIELDS}
        print(f"{cache} holds patches of another recipe: rendering them again", file=sys.stderr)
    jobs = [(seed0 + k, k, False, n_frames, per_frame) for k in range(n_clips)]
    jobs += [(SHORT_SEED0 + k, k, True, n_frames, per_frame) for k in range(n_short)]
    t0 = time.perf_counter()
    parts: list[dict[str, np.ndarray]] = []
    n = processes or (os.cpu_count() or 1)
    with multiprocessing.get_context("spawn").Pool(n) as pool:
        for done, part in enumerate(pool.imap(_job, jobs, chunksize=4)):
            parts.append(part)
            if (done + 1) % 50 == 0:
                print(f"rendered {done + 1}/{len(jobs)} scenes in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    data = concat(parts)
    if cache:
        np.savez_compressed(cache, recipe=recipe, **data)
    return data


def concat(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {f: np.concatenate([p[f] for p in parts]) for f in FIELDS}
