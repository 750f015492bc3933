"""IN / OUT / TOO_CLOSE_TO_CALL from the contact point's distance and its 95 % interval.

The contact mark is a disc of `contact_radius_mm` around the contact point; the line occupies
−line_width_mm ≤ y ≤ 0 and y > 0 is OUT. With line_touch = "in" (tennis, padel) a mark touching
the line is IN, so the ball is OUT only when the whole mark lies beyond the outer edge
(y > contact_radius_mm). With line_touch = "out" the ball is IN only when the whole mark lies
inside the inner edge (y < −line_width_mm − contact_radius_mm).
"""

from __future__ import annotations

from dataclasses import dataclass

from appliance.errors import UsageError

IN, OUT, TOO_CLOSE, NO_BOUNCE = "IN", "OUT", "TOO_CLOSE_TO_CALL", "NO_BOUNCE"


@dataclass(frozen=True)
class Verdict:
    call: str  # IN | OUT | TOO_CLOSE_TO_CALL
    boundary_mm: float  # y of the decision boundary for the contact point
    margin_mm: float  # distance − boundary (positive: towards OUT)


def decision_boundary_mm(line_width_mm: float, contact_radius_mm: float, line_touch: str) -> float:
    if line_touch == "in":
        return float(contact_radius_mm)
    if line_touch == "out":
        return -float(line_width_mm) - float(contact_radius_mm)
    raise UsageError(f"line_touch must be 'in' or 'out', not {line_touch!r}", hint="set court.line_touch")


def true_call(distance_mm: float, line_width_mm: float, contact_radius_mm: float, line_touch: str) -> str:
    """The call for an exactly known distance (ground truth)."""
    b = decision_boundary_mm(line_width_mm, contact_radius_mm, line_touch)
    if line_touch == "in":
        return OUT if distance_mm > b else IN
    return IN if distance_mm < b else OUT


def decide(
    distance_mm: float, ci95_mm: tuple[float, float], line_width_mm: float, contact_radius_mm: float, line_touch: str
) -> Verdict:
    """A call only when the whole interval lies on one side of the boundary."""
    b = decision_boundary_mm(line_width_mm, contact_radius_mm, line_touch)
    lo, hi = float(min(ci95_mm)), float(max(ci95_mm))
    if lo > b:
        call = OUT
    elif hi < b:
        call = IN
    else:
        call = TOO_CLOSE
    return Verdict(call=call, boundary_mm=b, margin_mm=float(distance_mm) - b)
