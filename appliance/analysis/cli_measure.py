"""`courtside measure CLIP.ts --calibration calib.json`: the last bounce in a clip, IN or OUT.

Exit 0 with a verdict (NO_BOUNCE included, with its reason); typed errors (corrupt clip,
calibration for another image size, …) exit non-zero with a hint, never a traceback.

The track refinement needs each frame's shutter time (the ball's blur is its velocity × the
exposure). It comes from the `.idx` that `courtside clip` writes beside the clip, else from
`--exposure-us`, else from the configured camera; without any, the refinement is skipped and
the output says so.
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from appliance.errors import EXIT_OK, UsageError
from appliance.log import log_event

log = logging.getLogger("courtside.analysis.cli_measure")


@dataclass
class ExposureSource:
    """Where the frames' exposure comes from: `source` is index | option | config | none | off."""

    source: str
    exposure_us: float | None = None  # the one value (option, config) or the index's median
    per_frame: Callable[[np.ndarray], Sequence[float] | float] | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def value(self) -> Callable[[np.ndarray], Sequence[float] | float] | float | None:
        return self.per_frame if self.per_frame is not None else self.exposure_us


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("clip", help="a TS clip (courtside clip cuts one from the recording)")
    parser.add_argument("--calibration", required=True, help="calibration JSON from courtside calibrate")
    parser.add_argument("--config", dest="measure_config", help="configuration file for court and analysis settings")
    parser.add_argument("--ball-diameter-mm", type=float)
    parser.add_argument("--line-width-mm", type=float)
    parser.add_argument("--contact-radius-mm", type=float)
    parser.add_argument("--line-touch", choices=("in", "out"))
    parser.add_argument("--method", choices=("ballistic", "begira2d"))
    parser.add_argument("--model", help="ONNX ball detector (default: the shipped one)")
    parser.add_argument("--exposure-us", help="shutter of the clip's frames when it has no .idx beside it "
                        "(1/500, 2000us, 2ms)")
    parser.add_argument("--camera", help="the configured camera that shot the clip (its exposure_us is used "
                        "when the clip has no .idx and no --exposure-us is given)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--report", help="write the report PNG here")
    parser.add_argument("--replay", help="write the virtual replay clip of the bounce here (.mp4 or .ts; size and "
                        "rate from the config's [outputs], else 1920x1080 at 50 fps), as the daemon makes for a trigger")


def _config(args: argparse.Namespace):  # -> Config | None
    from appliance.config import load_config

    path = args.measure_config
    if path:
        return load_config(path)
    root = getattr(args, "config", None)
    if root and Path(root).exists():
        return load_config(root)
    return None


def index_exposures(idx_path: Path, t_ns: np.ndarray) -> list[float] | None:
    """Each decoded frame's exposure from the clip's index, matched by PTS (90 kHz). None when
    the index has no usable exposure. A muxer offset is allowed for by aligning first frames."""
    from appliance.recording.index import read_index

    recs = read_index(idx_path).records
    exp = recs["exposure_us"].astype(float)
    ok = np.isfinite(exp) & (exp > 0)
    if not len(recs) or not ok.any() or not len(t_ns):
        return None
    exp = np.where(ok, exp, float(np.median(exp[ok])))  # a repaired record may hold no exposure
    idx_pts = recs["pts"].astype(np.int64)
    dec_pts = np.round(np.asarray(t_ns, np.int64) * 9 / 100_000).astype(np.int64)
    half_frame = max(1, int(np.median(np.diff(idx_pts))) // 2) if len(idx_pts) > 1 else 900

    def nearest(offset: int) -> tuple[np.ndarray, np.ndarray]:
        want = dec_pts - offset
        hi = np.clip(np.searchsorted(idx_pts, want), 0, len(idx_pts) - 1)
        lo = np.clip(hi - 1, 0, len(idx_pts) - 1)
        j = np.where(np.abs(idx_pts[lo] - want) <= np.abs(idx_pts[hi] - want), lo, hi)
        return j, np.abs(idx_pts[j] - want)

    j, d = nearest(0)
    if np.any(d > half_frame):
        j, d = nearest(int(dec_pts[0] - idx_pts[0]))
    if np.any(d > half_frame):
        log_event(log, "clip_index_mismatch", logging.WARNING, path=str(idx_path), frames=len(t_ns),
                  records=len(recs), worst_ticks=int(d.max()))
    return exp[j].tolist()


def exposure_source(clip: str | Path, option: str | None, cfg: Any, camera: str | None) -> ExposureSource:
    """The clip's .idx, else --exposure-us, else the configured camera's exposure_us, else none."""
    from appliance.units import parse_shutter_us

    idx = Path(clip).with_suffix(".idx")
    if idx.is_file():
        from appliance.recording.errors import RecordingError

        try:
            exp = _index_median(idx)
        except (RecordingError, OSError) as exc:
            exp, why = None, f"clip index {idx} unreadable: {exc}"
        else:
            why = f"clip index {idx} holds no exposure"
        if exp is not None:
            return ExposureSource("index", exp, per_frame=lambda t_ns: index_exposures(idx, t_ns) or exp)
        notes = [why]
    else:
        notes = []
    if option:
        return ExposureSource("option", parse_shutter_us(option), notes=notes)
    if cfg is not None and cfg.cameras:
        if camera:
            return ExposureSource("config", float(cfg.camera(camera).exposure_us), notes=notes)
        values = {float(c.exposure_us) for c in cfg.cameras}
        if len(values) == 1:
            return ExposureSource("config", values.pop(), notes=notes)
        notes.append("the configured cameras differ in exposure_us: name the clip's with --camera")
    notes.append("track refinement skipped: the frames' exposure is unknown (no .idx beside the clip, "
                 "no --exposure-us, no configured camera)")
    return ExposureSource("none", None, notes=notes)


def _index_median(idx: Path) -> float | None:
    from appliance.recording.index import read_index

    exp = read_index(idx).records["exposure_us"].astype(float)
    exp = exp[np.isfinite(exp) & (exp > 0)]
    return float(np.median(exp)) if len(exp) else None


def run(args: argparse.Namespace) -> int:
    from appliance.analysis.calibration import load_calibration
    from appliance.analysis.measure import CourtGeometry, measure_clip

    cfg = _config(args)
    court = CourtGeometry.from_config(
        cfg.court if cfg else None,
        ball_diameter_mm=args.ball_diameter_mm,
        line_width_mm=args.line_width_mm,
        contact_radius_mm=args.contact_radius_mm,
        line_touch=args.line_touch,
    )
    method = args.method or (cfg.analysis.method if cfg else "ballistic")
    if args.replay and method != "ballistic":
        raise UsageError(f"--replay needs the ballistic method, not {method}: paper 001's 2D method gives the contact "
                         "point only, no flight to replay", hint="leave out --method, or pass --method ballistic")
    if args.replay and Path(args.replay).suffix.lower() not in (".mp4", ".ts"):
        raise UsageError(f"--replay {args.replay}: the clip is written as .mp4 or .ts", hint="name the file NAME.mp4 or NAME.ts")
    model = args.model or (cfg.analysis.model if cfg else None) or None
    threads = cfg.analysis.threads if cfg else 1
    cal = load_calibration(args.calibration)
    if args.camera and cfg is None:
        raise UsageError("--camera needs a configuration", hint="pass --config FILE, or --exposure-us")
    exposure = exposure_source(args.clip, args.exposure_us, cfg, args.camera)
    if cfg is not None and not cfg.analysis.refine_track:
        exposure = ExposureSource("off", None, notes=["track refinement off (analysis.refine_track = false)"])
    fit_processes = cfg.analysis.fit_processes if cfg else 0
    pool = None
    if fit_processes != 1 and exposure.value is not None:
        import threading

        from appliance.analysis.fitpool import FitPool

        pool = FitPool(fit_processes)
        threading.Thread(target=pool.warm_up, name="fit-pool-start", daemon=True).start()  # while the clip decodes
    try:
        m, frames = measure_clip(args.clip, cal, court, method=method, model_path=model, threads=threads,
                                 exposure_us=exposure.value, pool=pool)
    finally:
        if pool is not None:
            pool.close()
    notes = list(exposure.notes)
    if args.report:
        from appliance.outputs.report import render_report

        render_report(m, frames, cal, court.line_width_mm, court.contact_radius_mm, court.ball_diameter_mm, args.report)
    replay = _replay(args.replay, m, court, cfg, Path(args.clip).name, notes) if args.replay else None
    if args.json:
        doc = m.to_json()
        doc["exposure"] = {"source": exposure.source, "exposure_us": exposure.exposure_us,
                           "refined": "refine" in m.timings_ms}
        doc["notes"] = notes
        doc["replay"] = str(replay.path) if replay is not None else None
        print(json.dumps(doc))
        return EXIT_OK
    for note in notes:
        print(f"note: {note}")
    if replay is not None:
        print(f"replay: {replay.path} ({replay.frames} frames, {replay.width}x{replay.height} at {replay.fps:g} fps)")
    if m.bounce is None:
        print(f"NO_BOUNCE: {m.reason}")
        return EXIT_OK
    b = m.bounce
    side = "outside" if b.distance_to_line_mm > 0 else "inside"
    print(f"{m.verdict}: contact {abs(b.distance_to_line_mm):.1f} mm {side} the line's outer edge "
          f"(95 %: {b.ci95_mm[0]:+.1f} .. {b.ci95_mm[1]:+.1f} mm), x={b.x_mm:.0f} mm, frame {b.frame}, {b.method}")
    for other in m.bounces[:-1]:
        print(f"  earlier bounce: frame {other.frame}, x={other.x_mm:.0f} mm, {other.distance_to_line_mm:+.1f} mm")
    print("  timings: " + ", ".join(f"{k} {v:.0f} ms" for k, v in m.timings_ms.items()))
    return EXIT_OK


def _replay(path: str, m: Any, court: Any, cfg: Any, clip_name: str, notes: list[str]) -> Any:
    """The daemon's replay clip of the measured bounce (outputs.replay), or None with a note."""
    if m.bounce is None:
        notes.append(f"no replay written: no bounce measured ({m.reason})")
        return None
    from appliance.outputs.replay import ReplaySettings, render_replay, replay_input

    b = m.bounce
    inp = replay_input(b, m.verdict, b.distance_to_line_mm, b.ci95_mm, court.line_width_mm, court.ball_diameter_mm,
                       court.contact_radius_mm, title=f"COURTSIDE REPLAY  {clip_name}")
    return render_replay(inp, path, ReplaySettings.from_outputs(cfg.outputs if cfg is not None else None))
