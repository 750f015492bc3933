"""Ball flight: piecewise ballistic motion under gravity (optional quadratic drag) with bounces.

Units: mm, s, mm/s. The ball's centre bounces on the plane z = radius; the contact point is the
court point under the centre at that instant. Without drag every segment is a parabola and the
contact is the exact root of a quadratic; with drag segments are integrated (DOP853, dense
output) and the contact is refined by Brent's method to well under 1 µs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from appliance.errors import UsageError

G_MM_S2 = 9806.65
_MIN_BOUNCE_VZ_MM_S = 150.0  # below this the ball stops bouncing and rolls
_ROLL_DECEL_MM_S2 = 400.0  # rolling resistance
_MAX_BOUNCES = 40
_G_VEC = np.array([0.0, 0.0, -G_MM_S2])


@dataclass(frozen=True)
class BallParams:
    diameter_mm: float = 63.0
    restitution: float = 0.55  # |vz_out| / |vz_in|
    friction: float = 0.3  # Coulomb coefficient of the sliding contact
    drag_k: float = 0.0  # quadratic drag: a = -drag_k·|v|·v, in 1/mm (tennis ≈ 2e-5)

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2.0


@dataclass(frozen=True)
class Bounce:
    t_s: float
    x_mm: float
    y_mm: float
    v_in: np.ndarray
    v_out: np.ndarray


def bounce_response(v_in: np.ndarray, params: BallParams) -> np.ndarray:
    """Velocity after a bounce: vz reversed and scaled by the restitution; the tangential speed
    loses a Coulomb friction impulse, capped at 2/7 of it (a solid sphere starts rolling)."""
    v = np.asarray(v_in, dtype=np.float64)
    vt = v[:2]
    s = float(np.hypot(*vt))
    out = np.array([vt[0], vt[1], -params.restitution * v[2]])
    if s > 0:
        dv = min(params.friction * (1.0 + params.restitution) * abs(v[2]), 2.0 / 7.0 * s)
        out[:2] = vt * (1.0 - dv / s)
    return out


# ------------------------------------------------------------------------------ segments
@dataclass
class _Segment:
    t0_s: float
    t1_s: float
    p0: np.ndarray
    v0: np.ndarray
    kind: str  # "ballistic", "drag", "roll"
    sol: Any = None  # OdeSolution for drag segments

    def state(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = t - self.t0_s
        if self.kind == "ballistic":
            pos = self.p0 + np.outer(tau, self.v0) + 0.5 * np.outer(tau * tau, _G_VEC)
            vel = self.v0 + np.outer(tau, _G_VEC)
            return pos, vel
        if self.kind == "drag":
            y = self.sol(t)  # (6, n)
            return y[:3].T, y[3:].T
        # rolling on the court with constant deceleration until it stops
        speed = float(np.hypot(*self.v0[:2]))
        if speed <= 0:
            n = len(t)
            return np.tile(self.p0, (n, 1)), np.zeros((n, 3))
        u = np.array([self.v0[0] / speed, self.v0[1] / speed, 0.0])
        tc = np.minimum(tau, speed / _ROLL_DECEL_MM_S2)
        dist = speed * tc - 0.5 * _ROLL_DECEL_MM_S2 * tc * tc
        pos = self.p0 + np.outer(dist, u)
        vel = np.outer(speed - _ROLL_DECEL_MM_S2 * tc, u)
        return pos, vel


def _drag_rhs(k: float):
    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        v = y[3:]
        a = _G_VEC - k * np.linalg.norm(v) * v
        return np.concatenate([v, a])

    return rhs


def _ballistic_contact_dt(z0: float, vz0: float, r: float) -> float | None:
    """Smallest dt > 0 with z0 + vz0·dt − g/2·dt² = r (descending), or None."""
    a, b, c = -0.5 * G_MM_S2, vz0, z0 - r
    disc = b * b - 4 * a * c
    if disc < 0:
        return None
    sq = np.sqrt(disc)
    # Numerically stable roots of a·dt² + b·dt + c.
    q = -0.5 * (b + np.copysign(sq, b)) if b != 0 else -0.5 * sq
    roots = [q / a, c / q] if q != 0 else [0.0]
    pos = [x for x in roots if x > 1e-12]
    return min(pos) if pos else None


def _integrate_drag(p0: np.ndarray, v0: np.ndarray, t0: float, t1: float, params: BallParams):
    """Integrate from t0 towards t1 (either direction), stopping at a ground contact.
    Returns (OdeSolution, t_contact or None, state at the end)."""
    r = params.radius_mm
    forward = t1 > t0

    def ground(_t: float, y: np.ndarray) -> float:
        return y[2] - r

    ground.terminal = True
    ground.direction = -1.0  # along the integration, z − r goes from + to −
    sol = solve_ivp(
        _drag_rhs(params.drag_k),
        (t0, t1),
        np.concatenate([p0, v0]),
        method="DOP853",
        dense_output=True,
        events=ground,
        rtol=1e-11,
        atol=1e-9,
    )
    tc = None
    if sol.t_events[0].size:
        te = float(sol.t_events[0][0])
        # solve_ivp already root-finds the event; polish it on the dense output to ~1e-12 s.
        lo, hi = sorted((max(te - 1e-5, min(t0, te)), min(te + 1e-5, max(t0, te))))
        f = lambda t: float(sol.sol(t)[2] - r)  # noqa: E731
        tc = brentq(f, lo, hi, xtol=1e-13, rtol=1e-15) if lo < hi and f(lo) * f(hi) < 0 else te
    return sol.sol, tc, sol.y[:, -1]


# ------------------------------------------------------------------------------ flight
@dataclass
class Flight:
    params: BallParams
    t_start_s: float
    t_end_s: float
    segments: list[_Segment] = field(default_factory=list)
    bounces: list[Bounce] = field(default_factory=list)

    # -------------------------------------------------------------- evaluation
    def _eval(self, t_s: Any) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_s, dtype=np.float64)
        flat = t.reshape(-1)
        pos = np.full((flat.size, 3), np.nan)
        vel = np.full((flat.size, 3), np.nan)
        starts = np.array([s.t0_s for s in self.segments])
        inside = (flat >= self.t_start_s) & (flat <= self.t_end_s)
        idx = np.clip(np.searchsorted(starts, flat, side="right") - 1, 0, len(self.segments) - 1)
        for i, seg in enumerate(self.segments):
            m = inside & (idx == i)
            if m.any():
                pos[m], vel[m] = seg.state(flat[m])
        return pos.reshape(t.shape + (3,)), vel.reshape(t.shape + (3,))

    def position(self, t_s: Any) -> np.ndarray:
        """Ball centre (…,3) mm at times t_s (…); NaN outside [t_start_s, t_end_s]."""
        return self._eval(t_s)[0]

    def velocity(self, t_s: Any) -> np.ndarray:
        return self._eval(t_s)[1]

    def active(self, t_s: float) -> bool:
        return self.t_start_s <= t_s <= self.t_end_s

    # -------------------------------------------------------------- construction
    def _simulate_from(self, p: np.ndarray, v: np.ndarray, t: float) -> None:
        """Append segments from state (p, v) at time t until t_end_s."""
        prm = self.params
        r = prm.radius_mm
        while t < self.t_end_s:
            if len(self.bounces) >= _MAX_BOUNCES or (abs(p[2] - r) < 1e-6 and abs(v[2]) < _MIN_BOUNCE_VZ_MM_S):
                self.segments.append(_Segment(t, self.t_end_s, np.array([p[0], p[1], r]), np.array([v[0], v[1], 0.0]), "roll"))
                return
            if prm.drag_k > 0:
                sol, tc, _ = _integrate_drag(p, v, t, self.t_end_s + 1.0, prm)
                if tc is None:
                    self.segments.append(_Segment(t, self.t_end_s, p, v, "drag", sol))
                    return
                self.segments.append(_Segment(t, tc, p, v, "drag", sol))
                y = sol(tc)
                pc, vin = np.array([y[0], y[1], r]), y[3:].copy()
            else:
                dt = _ballistic_contact_dt(p[2], v[2], r)
                if dt is None:  # cannot happen under gravity from above the court
                    raise UsageError("the ball never reaches the court", hint="start it above z = radius")
                tc = t + dt
                self.segments.append(_Segment(t, tc, p, v, "ballistic"))
                pc = p + v * dt + 0.5 * _G_VEC * dt * dt
                pc[2] = r
                vin = v + _G_VEC * dt
            vout = bounce_response(vin, prm)
            if tc <= self.t_end_s:
                self.bounces.append(Bounce(float(tc), float(pc[0]), float(pc[1]), vin, vout))
            p, v, t = pc, vout, tc

    @classmethod
    def from_launch(
        cls, p0_mm: Any, v0_mm_s: Any, t0_s: float, params: BallParams | None = None, t_end_s: float | None = None
    ) -> "Flight":
        prm = params or BallParams()
        p0 = np.asarray(p0_mm, dtype=np.float64).reshape(3).copy()
        v0 = np.asarray(v0_mm_s, dtype=np.float64).reshape(3).copy()
        if p0[2] < prm.radius_mm - 1e-9:
            raise UsageError(f"launch height {p0[2]:.1f} mm is below the ball's radius", hint="start at z ≥ radius")
        fl = cls(prm, float(t0_s), float(t0_s + 10.0 if t_end_s is None else t_end_s))
        fl._simulate_from(p0, v0, fl.t_start_s)
        return fl

    @classmethod
    def through_bounce(
        cls,
        contact_xy_mm: Any,
        t_contact_s: float,
        v_in_mm_s: Any,
        params: BallParams | None = None,
        t_start_s: float | None = None,
        t_end_s: float | None = None,
    ) -> "Flight":
        """A flight whose first bounce is exactly at `contact_xy_mm` at `t_contact_s`, arriving
        with velocity `v_in_mm_s` (vz < 0). `t_start_s` is moved later if the ball would have
        been below the court then (it starts from that earlier contact instead)."""
        prm = params or BallParams()
        r = prm.radius_mm
        vin = np.asarray(v_in_mm_s, dtype=np.float64).reshape(3).copy()
        if vin[2] >= 0:
            raise UsageError("v_in must point down (vz < 0) at the contact", hint="give a negative z velocity")
        pc = np.array([float(contact_xy_mm[0]), float(contact_xy_mm[1]), r])
        tc = float(t_contact_s)
        t_start = tc - 1.0 if t_start_s is None else float(t_start_s)
        if t_start >= tc:
            raise UsageError("t_start_s must be before t_contact_s", hint="start the flight earlier")
        fl = cls(prm, t_start, float(tc + 2.0 if t_end_s is None else t_end_s))
        if prm.drag_k > 0:
            sol, t_prev, _ = _integrate_drag(pc, vin, tc, t_start, prm)
            if t_prev is not None:
                fl.t_start_s = t_prev
            y0 = sol(fl.t_start_s)
            fl.segments.append(_Segment(fl.t_start_s, tc, y0[:3].copy(), y0[3:].copy(), "drag", sol))
        else:
            t_prev = tc + 2.0 * vin[2] / G_MM_S2  # the parabola's earlier crossing of z = r
            fl.t_start_s = max(t_start, t_prev)
            tau = fl.t_start_s - tc
            p0 = pc + vin * tau + 0.5 * _G_VEC * tau * tau
            p0[2] = max(p0[2], r)
            fl.segments.append(_Segment(fl.t_start_s, tc, p0, vin + _G_VEC * tau, "ballistic"))
        vout = bounce_response(vin, prm)
        if tc <= fl.t_end_s:
            fl.bounces.append(Bounce(tc, pc[0], pc[1], vin, vout))
        fl._simulate_from(pc, vout, tc)
        return fl
