"""Ball detector (placeholder record while the model lands)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Detection:
    frame: int
    u: float
    v: float
    radius_px: float
    score: float
