"""The centre network: where in a full-resolution 3-frame patch the ball's centre is.

Input (N, 3, PATCH, PATCH) float32 raw grey levels 0..255 of the frames (prev, cur, next) around the
detector's hit; output (N, 2): the centre (x, y) in patch pixels (pixel j's centre at j). The
convolutions keep full resolution (no stride: a sub-pixel answer needs the pixels) and grow their
reach by dilation to ~21 px, a near ball and its rim; a per-pixel score map is turned into a
position by a soft arg-max (integral regression), so the answer is equivariant to where the patch
was cut and needs no fully connected layer.
"""

from __future__ import annotations

import torch
from torch import nn

from appliance.analysis.centre import PATCH
from training.model import _block, motion_stack


class CentreNet(nn.Module):
    def __init__(self, width: int = 16) -> None:
        super().__init__()
        w = width
        self.body = nn.Sequential(
            _block(5, w),  # 3 frames + 2 differences, as the detector network
            _block(w, w),
            _block(w, w, dilation=2),
            _block(w, w, dilation=4),
            _block(w, w, dilation=2),
        )
        self.head = nn.Conv2d(w, 1, 1)
        ys, xs = torch.meshgrid(torch.arange(PATCH, dtype=torch.float32), torch.arange(PATCH, dtype=torch.float32),
                                indexing="ij")
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logit = self.head(self.body(motion_stack(x))).flatten(1)
        prob = torch.softmax(logit, dim=1)
        return prob @ self.grid
