"""What one camera's centres can tell about a bounce: the fit's own uncertainty (Cramér-Rao, from
its Jacobian at the fitted flight) of the distance to the line, and what more information would
give. Figures, not a timed test:

    python -m bench.information [--seed 2040] [--bounces 60] [--noise-px 0.3]

Each begira bounce is calibrated from clicked marks as in bench.accuracy and fitted on its true
silhouette centres with white noise of --noise-px. Printed, as means over the bounces:
- the fit's empirical error against its σ (an efficient fit has RMS(error / σ) ≈ 1);
- σ of the distance to the line, and σ where the contact's time or depth were known exactly;
- σ with what the fit does not use: the ball's apparent radius (a depth cue), physical priors (the
  heading kept through the bounce, the horizontal speed ratio, the restitution), the ball's shadow
  on the court as a second view (its centre to --shadow-px, the light's direction known or fitted);
- σ with the same flight seen at 100 and 200 fps.
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any, Callable

import numpy as np

from appliance.analysis import bounce as B
from appliance.analysis.measure import _observations, measure_track
from bench import accuracy as A


def _sigma_y(F: np.ndarray, keep: list[int]) -> float:
    """σ of y_c (parameter 2) from the Fisher information F restricted to the parameters `keep`."""
    C = np.linalg.pinv(F[np.ix_(keep, keep)])
    return float(np.sqrt(C[keep.index(2), keep.index(2)]))


def _jac(res: Callable[[np.ndarray], np.ndarray], p: np.ndarray) -> np.ndarray:
    steps = np.concatenate([B.FLIGHT_STEPS, [1e-4, 1e-4]])[: len(p)]
    return B.central_jacobian(res, p, steps)


def one_case(seed: int, noise_px: float, shadow_px: float, radius_px: float) -> dict[str, float] | None:
    from hw_mocks.presets import make_world

    rng = np.random.default_rng([seed, 0xACC])
    world = make_world("begira", seed, players=int(seed % 2), seen_s=A.SEEN_S)
    cfg, truth = world.config, world.bounces()[0]
    cal = A.calibrate_case(world, rng)
    t_ns = A.frame_times(truth.t_ns, cfg.fps, rng)
    points = A.oracle_points(world, t_ns, noise_px, rng)
    m = measure_track(points, cal, A.bench_court(cfg), "ballistic")
    b = A.triggered_bounce(m, truth.t_ns)
    if b is None:
        return None
    obs = _observations(sorted(points, key=lambda q: q.t_ns))
    r_mm = cfg.ball.radius_mm
    first = int(obs.t_ns[0])
    t_all = (obs.t_ns - first) * 1e-9
    tc = (b.t_ns - first) * 1e-9
    lo, hi = B._window(t_all, tc, B.BallisticParams().window_frames * B._frame_dt_s(t_all))
    t = t_all[lo:hi]
    cam = B._Camera(cal)
    L = np.asarray(cfg.light_dir, float)
    p = np.concatenate([[tc, b.x_mm, b.y_mm], b.v_in_mm_s, b.v_out_mm_s, L[:2] / L[2]])

    def centres(q: np.ndarray, times: np.ndarray = t) -> np.ndarray:
        return B._residuals(q[:9], cam, np.zeros((len(times), 2)), times, r_mm, 0.0) / noise_px

    def radii(q: np.ndarray) -> np.ndarray:  # apparent radius f·R/depth
        X = B._positions(q[:9], t - q[0], r_mm, 0.0)
        return cam.K[0, 0] * r_mm / (X @ cam.R.T + cam.t)[:, 2] / radius_px

    def priors(q: np.ndarray) -> np.ndarray:  # heading to 1°, speed ratio and restitution to 5 %
        a, c = q[3:5], q[6:8]
        ha, hc = np.hypot(*a), np.hypot(*c)
        return np.array([(a[0] * c[1] - a[1] * c[0]) / (ha * hc) / np.sin(np.radians(1.0)), hc / ha / 0.05,
                         -q[8] / q[5] / 0.05])

    def shadow(q: np.ndarray) -> np.ndarray:  # the shadow's centre: the ball carried along the light onto z = 0
        X = B._positions(q[:9], t - q[0], r_mm, 0.0)
        S = np.column_stack([X[:, 0] - q[9] * X[:, 2], X[:, 1] - q[10] * X[:, 2], np.zeros(len(t))])
        pc = S @ cam.R.T + cam.t
        uv = pc[:, :2] / pc[:, 2:3] * [cam.K[0, 0], cam.K[1, 1]] + [cam.K[0, 2], cam.K[1, 2]]
        return uv.ravel() / shadow_px

    J = _jac(centres, p)
    F = J.T @ J
    flight, both = list(range(9)), list(range(11))
    Jr, Jp, Js = _jac(radii, p), _jac(priors, p), _jac(shadow, p)
    out = {
        "error_mm": b.distance_to_line_mm - truth.distance_to_line_mm,
        "sigma_mm": b.sigma_mm / B.BallisticParams().ci_inflation,  # the fit's and the calibration's, not inflated
        "ball": _sigma_y(F, flight),
        "time known": _sigma_y(F, [i for i in flight if i != 0]),
        "depth known": _sigma_y(F, [i for i in flight if i != 1]),
        "+ radius": _sigma_y(F + Jr.T @ Jr, flight),
        "+ priors": _sigma_y(F + Jp.T @ Jp, flight),
        "+ shadow, light known": _sigma_y(F + Js.T @ Js, flight),
        "+ shadow, light fitted": _sigma_y(F + Js.T @ Js, both),
    }
    for fps in (100.0, 200.0):
        tt = np.arange(t[0], t[-1] + 1e-9, 1.0 / fps)
        Jf = _jac(lambda q: centres(q, tt), p)
        out[f"{fps:.0f} fps"] = _sigma_y(Jf.T @ Jf, flight)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=2040, help="first world seed (default: the dev seeds)")
    ap.add_argument("--bounces", type=int, default=60)
    ap.add_argument("--noise-px", type=float, default=0.3, help="white noise on the true centres")
    ap.add_argument("--shadow-px", type=float, default=0.5, help="the shadow centre's error")
    ap.add_argument("--radius-px", type=float, default=0.1, help="the apparent radius's error")
    a = ap.parse_args(argv)
    logging.disable(logging.INFO)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = [r for s in range(a.seed, a.seed + a.bounces)
                                  if (r := one_case(s, a.noise_px, a.shadow_px, a.radius_px)) is not None]
    if not rows:
        print("no bounce measured")
        return 1
    e = np.array([r["error_mm"] for r in rows])
    ratio = e / np.array([r["sigma_mm"] for r in rows])
    print(f"{len(rows)} begira bounces (seeds {a.seed}..{a.seed + a.bounces - 1}), true centres + {a.noise_px} px white noise, "
          f"calibrated from clicked marks; one 50 fps camera")
    print(f"  fitted: mean |error| {np.mean(np.abs(e)):.2f} mm, RMS {np.sqrt(np.mean(e * e)):.2f} mm; "
          f"RMS(error / the fit's own sigma, calibration included) {np.sqrt(np.mean(ratio * ratio)):.2f} (1 = efficient)")
    print("  sigma of the distance to the line (Cramer-Rao at the fitted flight), mean mm:")
    for k in ("ball", "time known", "depth known", "+ radius", "+ priors", "+ shadow, light known",
              "+ shadow, light fitted", "100 fps", "200 fps"):
        note = {"+ radius": f" ({a.radius_px} px)", "+ shadow, light known": f" ({a.shadow_px} px)"}.get(k, "")
        print(f"    {k + note:<34} {np.mean([r[k] for r in rows]):6.2f}")
    print(f"  {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
