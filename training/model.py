"""The ball detector network: a small fully convolutional net on 3-frame crops (TrackNet-style).

Input (N, 3, CROP, CROP) float32 raw grey levels 0..255 of the frames (prev, cur, next) around a
proposal; output (N, 3, CROP/4, CROP/4): channel 0 the ball-centre logit of each 4×4 cell of the
current frame, channels 1-2 the centre's offset inside the cell (in cells, 0..1). Normalisation is
inside the network so the exported ONNX takes plain pixels.
"""

from __future__ import annotations

import torch
from torch import nn

CROP = 48
STRIDE = 4


def _block(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


def motion_stack(x: torch.Tensor) -> torch.Tensor:
    """(N, 3, H, W) grey levels -> (N, 5, H, W): the three frames contrast-normalised per crop
    (courts range from dark indoor to bright outdoor) and the current frame's differences from
    the previous and the next (motion made explicit)."""
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    std = x.std(dim=(1, 2, 3), keepdim=True).clamp(min=4.0)
    z = (x - mean) / std
    cur = z[:, 1:2]
    return torch.cat([z, cur - z[:, 0:1], cur - z[:, 2:3]], dim=1)


class BallNet(nn.Module):
    def __init__(self, width: int = 24) -> None:
        super().__init__()
        w = width
        # Downsample early: the classical refinement gives the sub-pixel centre, the net only
        # has to say "ball here, not a shoe" to within a cell; ~8 M multiply-adds per crop.
        self.body = nn.Sequential(
            _block(5, w // 2),  # 3 frames + 2 differences (cur-prev, cur-next): motion made explicit
            _block(w // 2, w, stride=2),
            _block(w, w + w // 3, stride=2),
            _block(w + w // 3, w + w // 3),
            _block(w + w // 3, w + w // 3, dilation=2),
            _block(w + w // 3, w + w // 3, dilation=4),
        )
        self.head = nn.Conv2d(w + w // 3, 3, 1)
        nn.init.constant_(self.head.bias, 0.0)
        with torch.no_grad():
            self.head.bias[0] = -4.0  # start from "no ball" (focal-loss practice)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.head(self.body(motion_stack(x)))
        return torch.cat([out[:, :1], torch.sigmoid(out[:, 1:])], dim=1)
