"""Train the ball detector on synthetic-world renders and export it to ONNX.

    python -m training.train_detector --out appliance/analysis/models/ball_detector.onnx

Reproducible data: scene seeds 0..clips-1 for training (evaluation uses seeds from 1_000_000 up),
torch seeded, CPU only. The training length is a time budget (--minutes; the machine is shared), so
the number of steps, and the weights, depend on the CPU's speed. CenterNet-style loss: focal loss
on the centre heatmap, L1 on the cell offset.

A second stage fine-tunes a trained model (--init) on fresh renders where half the scenes are shot
at 0.1-0.5 ms (--short-clips): balls frozen by a short shutter, whose centres the first stage's
0.5-8 ms exposures rarely show (`make model` runs both stages; see the model card).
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

from training.dataset import build_dataset
from training.model import CROP, STRIDE, BallNet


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


def step_by_the_clock(opt: torch.optim.Optimizer, loss: torch.Tensor, start: float, budget_s: float,
                      peak_lr: float) -> None:
    """One optimiser step on `loss`, then the learning rate scheduled by the clock (the machine is
    shared, so the budget is time, not steps): warm-up over 5 %, then cosine to zero at the end."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    frac = min(1.0, (time.perf_counter() - start) / budget_s)
    lr = peak_lr * min(1.0, frac / 0.05) * 0.5 * (1.0 + np.cos(np.pi * frac))
    for group in opt.param_groups:
        group["lr"] = lr


def load_onnx(path: str, width: int = 24) -> BallNet:
    """A BallNet with the weights of an exported model. The export folded each batch norm into its
    convolution, so the norms come back as identities carrying the folded bias; fine-tuning keeps
    them frozen (train() puts them in eval mode)."""
    import onnx
    from onnx import numpy_helper

    model = BallNet(width)
    inits = {i.name: numpy_helper.to_array(i).copy() for i in onnx.load(path).graph.initializer}
    folded = [a for n, a in inits.items() if not n.startswith("head.")]  # in graph order: weight, bias per block
    blocks = list(model.body)
    if len(folded) != 2 * len(blocks):
        raise ValueError(f"{path}: {len(folded)} folded tensors, expected {2 * len(blocks)} (not a BallNet({width}) export)")
    with torch.no_grad():
        for b, (w, bias) in zip(blocks, zip(folded[0::2], folded[1::2])):
            conv, bn = b[0], b[1]
            conv.weight.copy_(torch.from_numpy(w))
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(bias))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        model.head.weight.copy_(torch.from_numpy(inits["head.weight"]))
        model.head.bias.copy_(torch.from_numpy(inits["head.bias"]))
    return model


def train(data: dict[str, np.ndarray], minutes: float, seed: int = 0, width: int = 24,
          init: BallNet | None = None, peak_lr: float = 3e-3) -> BallNet:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    model = init if init is not None else BallNet(width)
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
    if init is not None:  # the folded norms stay identities (load_onnx)
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.eval()
    while time.perf_counter() < deadline:
        perm = torch.randperm(n, generator=g)
        for s in range(0, n - batch + 1, batch):
            idx = perm[s : s + batch]
            x, heat, off, mask = augment(X[idx], H[idx], O[idx], M[idx], g)
            out = model(x)
            loss_h = focal_loss(out[:, 0], heat, mask)
            loss_o = (F.l1_loss(out[:, 1:], off, reduction="none") * mask[:, None]).sum() / mask.sum().clamp(min=1.0)
            loss = loss_h + loss_o
            step_by_the_clock(opt, loss, start, budget, peak_lr)
            step += 1
            if step % 200 == 0:
                print(f"step {step} loss {loss_h.item():.4f} + {loss_o.item():.4f}", file=sys.stderr)
            if time.perf_counter() >= deadline:
                break
    model.eval()
    return model


def export_onnx(model: torch.nn.Module, path: str, side: int, input_name: str, output_name: str) -> None:
    """The model as ONNX (opset 17) taking (N, 3, side, side), any N."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    x = torch.zeros(4, 3, side, side)
    torch.onnx.export(
        model, x, path, input_names=[input_name], output_names=[output_name],
        dynamic_axes={input_name: {0: "n"}, output_name: {0: "n"}}, opset_version=17, dynamo=False,
    )


def export(model: BallNet, path: str) -> None:
    export_onnx(model, path, CROP, "crops", "maps")


def training_arguments(description: str, clips: int, minutes: float) -> argparse.ArgumentParser:
    """The options both trainings take (their defaults: `clips` scenes, `minutes` of training)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", required=True, help="the .onnx file to write")
    ap.add_argument("--clips", type=int, default=clips, help="rendered training scenes (seeds from 0)")
    ap.add_argument("--minutes", type=float, default=minutes, help="training time budget (CPU)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=24, help="consecutive frames rendered per scene")
    ap.add_argument("--cache", default=None, help="npz file to keep the rendered samples in")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=3e-3, help="peak learning rate")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = training_arguments(__doc__.splitlines()[0], clips=480, minutes=45.0)
    ap.add_argument("--init", default=None, help="fine-tune this exported model instead of training from scratch")
    ap.add_argument("--short-clips", type=int, default=0, help="extra scenes shot at 0.1-0.5 ms (seeds from 500)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    data = build_dataset(args.clips, 0, args.cache, args.frames, n_short=args.short_clips)
    n_pos = int(data["mask"].sum())
    print(f"{len(data['x'])} crops, {n_pos} with a ball, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    model = train(data, args.minutes, args.seed, init=load_onnx(args.init) if args.init else None, peak_lr=args.lr)
    export(model, args.out)
    info = {"crops": int(len(data["x"])), "balls": n_pos, "clips": args.clips, "frames": args.frames, "minutes": args.minutes, "short_clips": args.short_clips,
            "init": args.init, "lr": args.lr,
            "seconds_total": round(time.perf_counter() - t0)}
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
