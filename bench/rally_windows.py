"""Re-measure a daemon run's rally windows against the synthetic truth, camera by camera.

    .venv/bin/python -m pytest tests/e2e/test_daemon.py -k ten_rallies --basetemp=/tmp/r10
    .venv/bin/python -m bench.rally_windows /tmp/r10/test_ten_rallies_pressed_on_th0

For every verdict in the run's events.jsonl and every camera, the press's window (the one the daemon
kept beside its call, else cut out of the run's recording as `courtside clip` does) is measured as
the daemon measured it (the same calibration, the index's exposures; the result matches the live
one), and set beside the truth:
the bounce's distance, the centres' error on each tracked frame (the world's silhouette centre),
and the same fit on the true centres of the same frames (what the calibration alone leaves). It
says whether a miss comes from the centres, the calibration or the frames the camera saw.

Where two or more cameras measured the bounce, the joint fit (the daemon's call) is made again
from their measurements, then with the world's centres of the same frames, with the cameras' true
calibrations, and with both: the same question for the call as made.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class _Part:
    """One camera's measurement of a window, beside the world's centres and camera (for the joint rows)."""

    name: str
    measurement: object
    cal: object
    true_uv: np.ndarray  # the world's centre of each observation; NaN where the world has none
    true_cal: object
    truth_mm: float | None


def _run_path(run: Path, configured: str) -> Path:
    """A directory of the run's config inside `run` (the run's directory may have been copied
    elsewhere since: a CI run's basetemp), else where the config says."""
    inside = run / Path(configured).name
    return inside if inside.is_dir() else Path(configured)


def _row(e: dict, cam, cfg, court, det, clip_dir: Path, run: Path,
         points_frames: float = 0.0) -> tuple[str, _Part | None]:
    """One camera's row for trigger `e`, and its part of the joint rows (None where its call is not
    a ballistic fit)."""
    from appliance.analysis.calibration import load_calibration
    from appliance.analysis.cli_measure import index_exposures
    from appliance.analysis.measure import decode_clip, measure_track
    from appliance.analysis.tracker import TrackPoint
    from appliance.daemon import sim
    from appliance.daemon.pipeline import measure_window
    from appliance.recording.clip import write_clip
    from appliance.recording.index import read_index

    world, t0 = sim.sim_world(cam), int(cam.sim.world_t0_ns)
    # the window the daemon kept beside its call (outputs.keep_window), else cut from the recording
    clip = _run_path(run, cfg.outputs.dir) / f"{e['id']:06d}_{cam.name}.ts"
    if not (clip.is_file() and clip.with_suffix(".idx").is_file()):
        t_from = e["t_trigger_ns"] - int(cfg.trigger.before_s * 1e9)
        t_to = e["t_trigger_ns"] + int(cfg.trigger.after_s * 1e9)
        clip = clip_dir / f"{e['id']:06d}_{cam.name}.ts"
        rec_dir = _run_path(run, cfg.recording.dir)
        write_clip(rec_dir, cam.name, t_from, t_to, clip)
    frames, t_pts = decode_clip(clip)
    exposure = index_exposures(clip.with_suffix(".idx"), t_pts)
    t_ns = np.asarray(read_index(clip.with_suffix(".idx")).records["t_ns"], np.int64)  # the sensor clock
    if len(t_ns) != len(frames):
        return f"#{e['id']} {cam.name}: {len(frames)} frames decoded, {len(t_ns)} indexed; skipped", None
    truth = sim.truth_bounces({cam.name: world}, t0, int(t_ns[0]), int(t_ns[-1]))
    truth_mm = truth[0].distance_to_line_mm if truth else None
    live = next((c for c in e.get("cameras") or [] if c.get("camera") == cam.name), {})
    live_mm = (live.get("bounce") or {}).get("distance_to_line_mm")
    local = run / Path(cam.calibration).name
    cal = load_calibration(local if local.is_file() else cam.calibration)
    # the daemon's steps (track, refinement, fit, the call on the last bounce before the press);
    # the centres the fit saw come back with it
    m = measure_window(frames, list(t_ns), exposure, cal, court, "ballistic", det, int(e["t_trigger_ns"]), {})
    obs = m.observations
    if obs is None:
        return f"#{e['id']} {cam.name}: {m.reason} (live {live_mm}), truth {truth_mm}", None
    errs, true_pts, near = [], [], []
    true_uv = np.full((len(obs), 2), np.nan)
    period_ns = 1e9 / float(cam.fps)
    for j, (frame, t, (u, v), r) in enumerate(zip(obs.frame, obs.t_ns, obs.uv, obs.radius_px)):
        ft = world.frame_truth(int(t) - t0)
        if ft.center_mm is None:
            continue
        tu = world.camera.silhouette_center_px(np.array([ft.center_mm]), world.config.ball.radius_mm)[0]
        true_uv[j] = tu
        errs.append((u - tu[0], v - tu[1]))
        if truth and abs(int(t) - truth[0].t_ns) <= points_frames * period_ns:
            near.append(f"\n      {(int(t) - truth[0].t_ns) / period_ns:+6.2f} frames from the contact: error "
                        f"({u - tu[0]:+.2f}, {v - tu[1]:+.2f}) px, radius {r:.2f} px (true {ft.radius_px or float('nan'):.2f})")
        true_pts.append(TrackPoint(int(frame), int(t), float(tu[0]), float(tu[1]), float(r), 0.9))
    oracle = measure_track(true_pts, cal, court, "ballistic")
    # its bounce nearest the measured one: on clean centres a later split (the ball leaving the
    # view, the rally's next contact) can pass for a confident bounce where the noisy one did not
    near_t = m.bounce.t_ns if m.bounce else (truth[0].t_ns if truth else None)
    o_b = min(oracle.bounces, key=lambda q: abs(q.t_ns - near_t)) if oracle.bounces and near_t is not None else oracle.bounce
    er = np.array(errs) if errs else np.zeros((0, 2))
    part = None
    if m.bounce is not None and m.bounce.method == "ballistic":
        wc = world.camera
        true_cal = dataclasses.replace(cal, K=wc.K.copy(), dist=wc.dist.copy(), rvec=np.asarray(wc.rvec, float).copy(),
                                       tvec=np.asarray(wc.tvec, float).copy(), param_cov=None)
        part = _Part(cam.name, m, cal, true_uv, true_cal, truth_mm)

    def mm(x) -> str:
        return "   --  " if x is None else f"{x:+7.1f}"

    b = m.bounce
    ci = f"[{b.ci95_mm[0]:+.0f}, {b.ci95_mm[1]:+.0f}]" if b else ""
    sides = f"in {b.n_in} out {b.n_out}" if b else ""
    return (f"#{e['id']:<3d} {cam.name}  truth {mm(truth_mm)}  live {mm(live_mm)}  again {mm(b.distance_to_line_mm if b else None)} "
            f"{ci:14s} {sides:13s} true centres {mm(o_b.distance_to_line_mm if o_b else None)}  "
            f"centres: {len(er)} pts, RMS {np.sqrt((er ** 2).sum(1).mean()) if len(er) else float('nan'):.2f} px, "
            f"mean ({er[:, 0].mean() if len(er) else float('nan'):+.2f}, {er[:, 1].mean() if len(er) else float('nan'):+.2f}) px"
            + "".join(near)), part


def _joint_row(ident: int, parts: list[_Part], court, sync_s: float) -> str | None:
    """The joint fit of the cameras' measurements again, then with the world's centres, the true
    calibrations, and both (the points without a world centre left out of those)."""
    from appliance.analysis.bounce import BallisticParams, BounceError
    from appliance.analysis.joint import View, fit_joint

    if len(parts) < 2 or parts[0].truth_mm is None:
        return None

    def joint(true_centres: bool, true_cal: bool) -> str:
        views = []
        for q in parts:
            obs = q.measurement.observations
            if true_centres:
                have = ~np.isnan(q.true_uv[:, 0])
                obs = dataclasses.replace(obs.subset(have), uv=q.true_uv[have])
            views.append(View(q.name, obs, q.true_cal if true_cal else q.cal, q.measurement.bounce))
        try:
            f = fit_joint(views, BallisticParams(ball_radius_mm=court.ball_diameter_mm / 2.0), sync_s=sync_s)
        except BounceError as exc:
            return f"refused ({exc.reason})"
        return f"{f.distance_to_line_mm:+7.1f} [{f.ci95_mm[0]:+.0f}, {f.ci95_mm[1]:+.0f}]"

    return (f"#{ident:<3d} joint  truth {parts[0].truth_mm:+7.1f}  again {joint(False, False)}  true centres "
            f"{joint(True, False)}  true calibrations {joint(False, True)}  both {joint(True, True)}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", help="a daemon run's directory: courtside.toml, its recordings and out/events.jsonl")
    ap.add_argument("--ids", help="comma-separated trigger ids (default: every verdict)")
    ap.add_argument("--points", type=float, default=0.0, metavar="FRAMES",
                    help="also print each centre's error within this many frames of the true contact")
    a = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    from appliance.analysis.detector import BallDetector
    from appliance.analysis.measure import CourtGeometry
    from appliance.config import load_config
    from appliance.outputs.events import read_events

    run = Path(a.run_dir)
    cfg = load_config(run / "courtside.toml")
    if any(c.driver != "mock" for c in cfg.cameras):
        print("rally_windows: needs a run on mock cameras (their world is the truth)", file=sys.stderr)
        return 2
    court = CourtGeometry.from_config(cfg.court)
    det = BallDetector()
    want = {int(x) for x in a.ids.split(",")} if a.ids else None
    verdicts = [e for e in read_events(_run_path(run, cfg.outputs.dir)) if e.get("kind") == "verdict" and e.get("t_trigger_ns")]
    print("distances in mm from the line's outer edge; live = the daemon's call for the camera, again = re-measured "
          "here, true centres = the same fit on the world's centres of the same frames")
    with tempfile.TemporaryDirectory() as d:
        for e in verdicts:
            if want is None or e["id"] in want:
                parts: list[_Part] = []
                for cam in cfg.cameras:
                    row, part = _row(e, cam, cfg, court, det, Path(d), run, a.points)
                    print(row, flush=True)
                    if part is not None:
                        parts.append(part)
                if cfg.analysis.joint_fit:
                    line = _joint_row(e["id"], parts, court, cfg.analysis.camera_sync_ms * 1e-3)
                    if line:
                        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
