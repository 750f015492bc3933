"""One call from the cameras that watch a line: each measured the bounce on its own.

Cameras that agree (their 95 % intervals overlap) are combined by inverse-variance weighting, which
narrows the interval; where the daemon could fit one flight to all their centres
(analysis.joint_fit), that fit makes the call instead (joint_call). Cameras that contradict each other (disjoint intervals: at least one of them
is wrong, and nothing here says which) give no confident call: TOO_CLOSE_TO_CALL over the hull of
their intervals, with the reason — a wrong IN/OUT is worse than sending it to the umpire.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

from appliance.analysis.verdict import TOO_CLOSE, decide

Z95 = 1.959964
SAME_BOUNCE_NS = 60_000_000  # two cameras' contact times this close are the same bounce


@dataclass
class FusedCall:
    verdict: str
    distance_to_line_mm: float
    ci95_mm: tuple[float, float]
    cameras: list[str]  # the cameras the call rests on
    reason: str | None = None
    per_camera: dict[str, float] = field(default_factory=dict)


def _sigma(ci: Sequence[float]) -> float:
    return max((float(ci[1]) - float(ci[0])) / (2 * Z95), 1e-3)


def fuse(bounces: dict[str, dict[str, Any]], line_width_mm: float, contact_radius_mm: float,
         line_touch: str) -> FusedCall | None:
    """`bounces`: camera → measure.bounce_json(...) of the cameras that found a bounce."""
    if not bounces:
        return None
    ranked = sorted(bounces.items(), key=lambda kv: _sigma(kv[1]["ci95_mm"]))
    best_name, best = ranked[0]
    same = [(n, b) for n, b in ranked if abs(int(b["t_ns"]) - int(best["t_ns"])) <= SAME_BOUNCE_NS]
    dist = {n: float(b["distance_to_line_mm"]) for n, b in same}
    lo = [float(b["ci95_mm"][0]) for _, b in same]
    hi = [float(b["ci95_mm"][1]) for _, b in same]
    if max(lo) > min(hi):  # two intervals that do not meet: the cameras contradict each other
        text = ", ".join(f"{n} {dist[n]:+.0f} [{float(b['ci95_mm'][0]):+.0f}..{float(b['ci95_mm'][1]):+.0f}]"
                         for n, b in same)
        return FusedCall(TOO_CLOSE, dist[best_name], (min(lo), max(hi)), [n for n, _ in same],
                         reason=f"cameras disagree: {text} mm", per_camera=dist)
    w = [1.0 / _sigma(b["ci95_mm"]) ** 2 for _, b in same]
    d = sum(wi * dist[n] for wi, (n, _) in zip(w, same)) / sum(w)
    half = Z95 / math.sqrt(sum(w))
    ci = (d - half, d + half)
    v = decide(d, ci, line_width_mm, contact_radius_mm, line_touch)
    return FusedCall(v.call, d, ci, [n for n, _ in same], per_camera=dist)


def joint_call(fit: Any, fused: FusedCall, line_width_mm: float, contact_radius_mm: float, line_touch: str) -> FusedCall:
    """The call of a bounce fitted to the centres of the cameras `fused` rests on (a BounceFit of
    analysis.joint): its distance and interval, the cameras' own distances kept beside it."""
    v = decide(fit.distance_to_line_mm, fit.ci95_mm, line_width_mm, contact_radius_mm, line_touch)
    return FusedCall(v.call, float(fit.distance_to_line_mm), (float(fit.ci95_mm[0]), float(fit.ci95_mm[1])),
                     list(fused.cameras), per_camera=dict(fused.per_camera))
