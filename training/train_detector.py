"""Train the ball detector on synthetic-world renders and export it to ONNX.

    python -m training.train_detector --out appliance/analysis/models/ball_detector.onnx

Reproducible data: scene seeds 0..clips-1 for training (evaluation uses seeds from 1_000_000 up),
torch seeded, CPU only. The training length is a time budget (--minutes; the machine is shared), so
the number of steps, and the weights, depend on the CPU's speed. Defaults = the shipped model (v5). CenterNet-style loss: focal loss on the centre heatmap, L1 on the cell offset.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from training.dataset import clip_samples, render_clip
from training.model import CROP, STRIDE, BallNet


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


def build_dataset(n_clips: int, seed0: int = 0, cache: str | None = None, n_frames: int = 12) -> dict[str, np.ndarray]:
    if cache and os.path.isfile(cache):
        with np.load(cache) as z:
            return {k: z[k] for k in z.files}
    rng = np.random.default_rng(seed0)
    parts: dict[str, list[np.ndarray]] = {"x": [], "heat": [], "off": [], "mask": []}
    t0 = time.perf_counter()
    for k in range(n_clips):
        preset, options = SCENE_CYCLE[k % len(SCENE_CYCLE)]
        clip = render_clip(seed0 + k, n_frames=n_frames, preset=preset, world_options=options)
        x, heat, off, mask = clip_samples(clip, rng, jitter_pos=3)
        for name, a in zip(("x", "heat", "off", "mask"), (x, heat, off, mask)):
            parts[name].append(a)
        if (k + 1) % 50 == 0:
            print(f"rendered {k + 1}/{n_clips} clips in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    data = {k: np.concatenate(v) for k, v in parts.items()}
    if cache:
        np.savez_compressed(cache, **data)
    return data


def focal_loss(logit: torch.Tensor, heat: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of balls."""
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = -((1 - p) ** 2) * torch.log(p) * mask
    neg = -((1 - heat) ** 4) * (p**2) * torch.log(1 - p) * (1 - mask)
    return (pos.sum() + neg.sum()) / mask.sum().clamp(min=1.0)


TRAIN_CROP = 32  # the net is fully convolutional: train on 32×32 windows of the 48×48 crops


def window(x: torch.Tensor, heat: torch.Tensor, off: torch.Tensor, mask: torch.Tensor, g: torch.Generator):
    """A random TRAIN_CROP window, cell-aligned so the targets stay exact (2.25× less compute per step)."""
    k = (CROP - TRAIN_CROP) // STRIDE
    cx, cy = (int(v) for v in torch.randint(0, k + 1, (2,), generator=g))
    c = TRAIN_CROP // STRIDE
    return (
        x[:, :, cy * STRIDE : cy * STRIDE + TRAIN_CROP, cx * STRIDE : cx * STRIDE + TRAIN_CROP],
        heat[:, cy : cy + c, cx : cx + c],
        off[:, :, cy : cy + c, cx : cx + c],
        mask[:, cy : cy + c, cx : cx + c],
    )


def augment(x: torch.Tensor, heat: torch.Tensor, off: torch.Tensor, mask: torch.Tensor, g: torch.Generator):
    x, heat, off, mask = window(x, heat, off, mask, g)
    n = x.shape[0]
    flip = torch.rand(n, generator=g) < 0.5  # mirror left-right: the cell offset becomes 1 − offset
    off_f = off.flip(-1).clone()
    off_f[:, 0] = torch.where(mask.flip(-1) > 0, 1.0 - off_f[:, 0], off_f[:, 0])
    off = torch.where(flip[:, None, None, None], off_f, off)
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    heat = torch.where(flip[:, None, None], heat.flip(-1), heat)
    mask = torch.where(flip[:, None, None], mask.flip(-1), mask)
    rev = torch.rand(n, generator=g) < 0.5  # time reversed: the ball flies the other way
    x = torch.where(rev[:, None, None, None], x.flip(1), x)
    gain = torch.exp(torch.randn(n, 1, 1, 1, generator=g) * 0.25)
    bias = torch.randn(n, 1, 1, 1, generator=g) * 15.0
    x = (x * gain + bias).clamp(0, 255)
    return x, heat, off, mask


def train(data: dict[str, np.ndarray], minutes: float, seed: int = 0, width: int = 24) -> BallNet:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = BallNet(width)
    X = torch.from_numpy(data["x"]).float()
    H = torch.from_numpy(data["heat"])
    O = torch.from_numpy(data["off"])
    M = torch.from_numpy(data["mask"])
    n = X.shape[0]
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    batch = 128
    start = time.perf_counter()
    budget = minutes * 60.0
    deadline = start + budget
    step = 0
    model.train()
    while time.perf_counter() < deadline:
        perm = torch.randperm(n, generator=g)
        for s in range(0, n - batch + 1, batch):
            idx = perm[s : s + batch]
            x, heat, off, mask = augment(X[idx], H[idx], O[idx], M[idx], g)
            out = model(x)
            loss_h = focal_loss(out[:, 0], heat, mask)
            loss_o = (F.l1_loss(out[:, 1:], off, reduction="none") * mask[:, None]).sum() / mask.sum().clamp(min=1.0)
            loss = loss_h + loss_o
            opt.zero_grad()
            loss.backward()
            opt.step()
            # Schedule by the clock (the machine is shared): warm-up, then cosine to zero at the deadline.
            frac = min(1.0, (time.perf_counter() - start) / budget)
            lr = 3e-3 * min(1.0, frac / 0.05) * 0.5 * (1.0 + np.cos(np.pi * frac))
            for group in opt.param_groups:
                group["lr"] = lr
            step += 1
            if step % 200 == 0:
                print(f"step {step} loss {loss_h.item():.4f} + {loss_o.item():.4f}", file=sys.stderr)
            if time.perf_counter() >= deadline:
                break
    model.eval()
    return model


def export(model: BallNet, path: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    x = torch.zeros(4, 3, CROP, CROP)
    torch.onnx.export(
        model, x, path, input_names=["crops"], output_names=["maps"],
        dynamic_axes={"crops": {0: "n"}, "maps": {0: "n"}}, opset_version=17, dynamo=False,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="the .onnx file to write")
    ap.add_argument("--clips", type=int, default=480, help="rendered training scenes")
    ap.add_argument("--minutes", type=float, default=45.0, help="training time budget (CPU)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=24, help="consecutive frames rendered per scene")
    ap.add_argument("--cache", default=None, help="npz file to keep the rendered samples in")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    data = build_dataset(args.clips, 0, args.cache, args.frames)
    n_pos = int(data["mask"].sum())
    print(f"{len(data['x'])} crops, {n_pos} with a ball, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    model = train(data, args.minutes, args.seed)
    export(model, args.out)
    info = {"crops": int(len(data["x"])), "balls": n_pos, "clips": args.clips, "frames": args.frames, "minutes": args.minutes,
            "seconds_total": round(time.perf_counter() - t0)}
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
