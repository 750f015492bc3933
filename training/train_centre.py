"""Train the centre network on full-resolution patches of synthetic-world renders; export to ONNX.

    python -m training.train_centre --out appliance/analysis/models/ball_centre.onnx

Reproducible data: the detector's scene cycle, seeds 0..clips-1, and as many short-shutter scenes
(seeds from 500; evaluation uses seeds from 1_000_000); torch seeded, CPU only. The training length
is a time budget (--minutes), so the number of steps, and the weights, depend on the CPU's speed.
Loss: the distance (smooth L1, px) between the soft arg-max and the true centre.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from appliance.analysis.centre import PATCH
from training.centre_data import build_patches
from training.centre_model import CentreNet
from training.train_detector import export_onnx, step_by_the_clock, training_arguments


def augment(x: torch.Tensor, target: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Mirror left-right (the light's side with it), reverse time, change contrast and level."""
    n = x.shape[0]
    flip = torch.rand(n, generator=g) < 0.5
    x = torch.where(flip[:, None, None, None], x.flip(-1), x)
    target = target.clone()
    target[:, 0] = torch.where(flip, (PATCH - 1) - target[:, 0], target[:, 0])
    rev = torch.rand(n, generator=g) < 0.5
    x = torch.where(rev[:, None, None, None], x.flip(1), x)
    gain = torch.exp(torch.randn(n, 1, 1, 1, generator=g) * 0.25)
    bias = torch.randn(n, 1, 1, 1, generator=g) * 15.0
    return (x * gain + bias).clamp(0, 255), target


def train(data: dict[str, np.ndarray], minutes: float, seed: int = 0, width: int = 16,
          peak_lr: float = 3e-3, batch: int = 128) -> CentreNet:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = CentreNet(width)
    X = torch.from_numpy(data["x"])
    T = torch.from_numpy(data["target"]).float()
    n = X.shape[0]
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
    start = time.perf_counter()
    budget = minutes * 60.0
    step = 0
    model.train()
    while time.perf_counter() < start + budget:
        perm = torch.randperm(n, generator=g)
        for s in range(0, n - batch + 1, batch):
            idx = perm[s : s + batch]
            x, t = augment(X[idx].float(), T[idx], g)
            loss = F.smooth_l1_loss(model(x), t, beta=0.5)
            step_by_the_clock(opt, loss, start, budget, peak_lr)
            step += 1
            if step % 200 == 0:
                print(f"step {step} loss {loss.item():.4f}", file=sys.stderr)
            if time.perf_counter() >= start + budget:
                break
    model.eval()
    return model


def export(model: CentreNet, path: str) -> None:
    export_onnx(model, path, PATCH, "patches", "centres")


def main(argv: list[str] | None = None) -> int:
    ap = training_arguments(__doc__.splitlines()[0], clips=400, minutes=25.0)
    ap.add_argument("--short-clips", type=int, default=400, help="rendered short-shutter scenes (seeds from 500)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    data = build_patches(args.clips, args.short_clips, n_frames=args.frames, processes=args.threads, cache=args.cache)
    print(f"{len(data['x'])} patches, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    model = train(data, args.minutes, args.seed, peak_lr=args.lr)
    export(model, args.out)
    print(json.dumps({"patches": int(len(data["x"])), "clips": args.clips, "short_clips": args.short_clips,
                      "frames": args.frames, "minutes": args.minutes, "lr": args.lr,
                      "seconds_total": round(time.perf_counter() - t0)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
