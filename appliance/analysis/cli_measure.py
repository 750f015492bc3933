"""`courtside measure CLIP.ts --calibration calib.json`: the last bounce in a clip, IN or OUT.

Several clips of the same moment, one per camera (`courtside measure A.ts B.ts --calibration
a.json --calibration b.json`), are measured each and called together as the daemon calls its
cameras: one flight fitted to both cameras' centres (analysis.joint_fit), else their calls
averaged (daemon.fusion).

Exit 0 with a verdict (NO_BOUNCE included, with its reason); typed errors (corrupt clip,
calibration for another image size, …) exit non-zero with a hint, never a traceback.

The track refinement needs each frame's shutter time (the ball's blur is its velocity × the
exposure). It comes from the `.idx` that `courtside clip` writes beside the clip, else from
`--exposure-us`, else from the configured camera; without any, the refinement is skipped and
the output says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from appliance.config import AnalysisConfig, field_bounds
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
    parser.add_argument("clip", nargs="+", help="a TS clip (courtside clip cuts one from the recording); several: one "
                        "camera's each, of the same moment, called together as the daemon calls its cameras")
    parser.add_argument("--calibration", required=True, action="append",
                        help="calibration JSON from courtside calibrate (once per clip, in the clips' order)")
    parser.add_argument("--config", dest="measure_config", help="configuration file for court and analysis settings")
    parser.add_argument("--ball-diameter-mm", type=float)
    parser.add_argument("--line-width-mm", type=float)
    parser.add_argument("--contact-radius-mm", type=float)
    parser.add_argument("--line-touch", choices=("in", "out"))
    parser.add_argument("--method", choices=("ballistic", "begira2d"))
    parser.add_argument("--model", help="ONNX ball detector (default: the shipped one)")
    parser.add_argument("--centre-model", help="ONNX ball centre network (default: the shipped one)")
    parser.add_argument("--no-refine", action="store_true", help="leave the detector's centres unrefined "
                        "(as analysis.refine_track = false)")
    parser.add_argument("--no-joint-fit", action="store_true", help="several clips: average the cameras' own calls "
                        "instead of fitting one flight to them all (as analysis.joint_fit = false)")
    parser.add_argument("--camera-sync-ms", type=float, help="several clips: how far apart the cameras' frame "
                        "clocks may be in the joint fit (default: analysis.camera_sync_ms, else 1.0)")
    parser.add_argument("--exposure-us", help="shutter of the clip's frames when it has no .idx beside it "
                        "(1/500, 2000us, 2ms)")
    parser.add_argument("--camera", help="the configured camera that shot the clip (its exposure_us is used "
                        "when the clip has no .idx and no --exposure-us is given)")
    parser.add_argument("--press-ns", type=int, help="the trigger's moment on the sensor clock (t_trigger_ns in "
                        "events.jsonl; the clips' .idx maps it): the call is on the last bounce before it, as the "
                        "daemon calls a trigger's window (default: on the clip's last bounce)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--report", help="write the report PNG here")
    parser.add_argument("--replay", help="write the virtual replay clip of the bounce here (.mp4 or .ts; size and "
                        "rate from the config's [outputs], else 1920x1080 at 50 fps), as the daemon makes for a trigger")


def _config(args: argparse.Namespace):  # -> Config | None
    from appliance.config import load_config, load_config_if_present

    if args.measure_config:  # named for this command: it must be there
        return load_config(args.measure_config)
    return load_config_if_present(getattr(args, "config", None))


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
    centre_model = args.centre_model or (cfg.analysis.centre_model if cfg else None) or None
    threads = cfg.analysis.threads if cfg else 1
    if len(args.calibration) != len(args.clip):
        raise UsageError(f"{len(args.clip)} clips and {len(args.calibration)} calibrations",
                         hint="give one --calibration per clip, in the clips' order")
    if len(args.clip) > 1 and args.camera:
        raise UsageError("--camera names one camera, and these clips are several cameras'",
                         hint="measure clips cut by courtside clip (their .idx has the exposure), or pass --exposure-us")
    if len(set(args.clip)) != len(args.clip):
        raise UsageError("the same clip is given twice", hint="give each camera's clip once")
    sync_lo, sync_hi = field_bounds(AnalysisConfig, "camera_sync_ms")  # as the config allows it
    if args.camera_sync_ms is not None and not sync_lo <= args.camera_sync_ms <= sync_hi:
        raise UsageError(f"--camera-sync-ms {args.camera_sync_ms:g}: allowed {sync_lo:g} to {sync_hi:g} ms",
                         hint="give how far apart the cameras' frame clocks may be, as analysis.camera_sync_ms")
    cals = [load_calibration(c) for c in args.calibration]
    if args.camera and cfg is None:
        raise UsageError("--camera needs a configuration", hint="pass --config FILE, or --exposure-us")
    exposures = [exposure_source(c, args.exposure_us, cfg, args.camera) for c in args.clip]
    if args.no_refine or (cfg is not None and not cfg.analysis.refine_track):
        why = "--no-refine" if args.no_refine else "analysis.refine_track = false"
        exposures = [ExposureSource("off", None, notes=[f"track refinement off ({why})"])] * len(args.clip)
    fit_processes = cfg.analysis.fit_processes if cfg else 0
    pool = None
    if fit_processes != 1 and any(e.value is not None for e in exposures):
        import threading

        from appliance.analysis.fitpool import FitPool

        pool = FitPool(fit_processes)
        threading.Thread(target=pool.warm_up, name="fit-pool-start", daemon=True).start()  # while the clip decodes
    clocks = [_sensor_clock(c) for c in args.clip]  # each clip's .idx: where its frame times lie on the sensor clock
    presses = _presses(args.clip, clocks, args.press_ns)
    try:
        measured = [measure_clip(c, cal, court, method=method, model_path=model, threads=threads, exposure_us=e.value, pool=pool,
                                 press_ns=press, centre_model_path=centre_model)
                    for c, cal, e, press in zip(args.clip, cals, exposures, presses)]
    finally:
        if pool is not None:
            pool.close()
    if len(args.clip) > 1:
        return _run_several(args, cfg, court, measured, cals, exposures, clocks)
    (m, frames), cal, exposure = measured[0], cals[0], exposures[0]
    notes = list(exposure.notes)
    if args.report:
        from appliance.outputs.report import render_report

        render_report(m, frames, cal, court.line_width_mm, court.contact_radius_mm, court.ball_diameter_mm, args.report)
    replay = _replay(args.replay, m.bounce, m.verdict, m.reason, court, cfg, Path(args.clip[0]).name, notes) if args.replay else None
    if args.json:
        doc = m.to_json()
        doc["exposure"] = _exposure_json(exposure, m)
        doc["notes"] = notes
        doc["replay"] = str(replay.path) if replay is not None else None
        print(json.dumps(doc))
        return EXIT_OK
    _print_notes(notes, replay)
    if m.bounce is None:
        print(f"NO_BOUNCE: {m.reason}")
        return EXIT_OK
    print(_call_line(m.verdict, m.bounce) + f", frame {m.bounce.frame}, {m.bounce.method}")
    for other in m.bounces[:-1]:
        print(f"  earlier bounce: frame {other.frame}, x={other.x_mm:.0f} mm, {other.distance_to_line_mm:+.1f} mm")
    print("  timings: " + ", ".join(f"{k} {v:.0f} ms" for k, v in m.timings_ms.items()))
    return EXIT_OK


def _exposure_json(exposure: ExposureSource, m: Any) -> dict[str, Any]:
    return {"source": exposure.source, "exposure_us": exposure.exposure_us, "refined": "refine" in m.timings_ms}


def _print_notes(notes: list[str], replay: Any) -> None:
    for note in notes:
        print(f"note: {note}")
    if replay is not None:
        print(f"replay: {replay.path} ({replay.frames} frames, {replay.width}x{replay.height} at {replay.fps:g} fps)")


def _call_line(verdict: str, b: Any) -> str:
    side = "outside" if b.distance_to_line_mm > 0 else "inside"
    return (f"{verdict}: contact {abs(b.distance_to_line_mm):.1f} mm {side} the line's outer edge "
            f"(95 %: {b.ci95_mm[0]:+.1f} .. {b.ci95_mm[1]:+.1f} mm), x={b.x_mm:.0f} mm")


def _run_several(args: argparse.Namespace, cfg: Any, court: Any, measured: list[tuple[Any, list[np.ndarray]]],
                 cals: list[Any], exposures: list[ExposureSource], clocks: list[tuple[bytes, int] | None]) -> int:
    """Several cameras' clips of one moment, called together as the daemon calls its cameras."""
    from appliance.analysis.measure import bounce_json
    from appliance.daemon.fusion import CameraBounce, as_called, call_cameras, shown_camera

    names = [Path(c).name for c in args.clip]
    notes = [f"{names[i]}: {note}" for i, e in enumerate(exposures) for note in e.notes]
    # A clip's frame times start at its own first frame; its .idx says when that was on the
    # camera's sensor clock (`clocks`), the clock the cameras of one box share.
    same_clock = all(c is not None for c in clocks) and len({c[0] for c in clocks}) == 1  # type: ignore[index]
    if same_clock:
        measured = [(_on_sensor_clock(m, c[1]), frames) for (m, frames), c in zip(measured, clocks)]  # type: ignore[index]
    else:
        notes.append("the clips' frame times cannot be put on one clock (each needs the .idx courtside clip writes "
                     "beside it, all of one boot): their calls are averaged, not fitted as one flight")
    joint_on = same_clock and not args.no_joint_fit and (cfg is None or cfg.analysis.joint_fit)
    sync_ms = (args.camera_sync_ms if args.camera_sync_ms is not None else cfg.analysis.camera_sync_ms if cfg
               else AnalysisConfig.camera_sync_ms)
    fused, joint, refused = call_cameras([CameraBounce(n, m, cal) for n, (m, _), cal in zip(names, measured, cals)],
                                         court.line_width_mm, court.contact_radius_mm, court.line_touch,
                                         court.ball_diameter_mm / 2.0, sync_ms * 1e-3 if joint_on else None)
    # the report and the replay: the most certain clip's frames, with the call as made
    shown = shown_camera([m for m, _ in measured])
    if shown is None:  # no clip found a bounce: the first one's frames
        shown = 0
    m_shown, frames = measured[shown]
    called = as_called(m_shown, joint, fused)
    # the call as a bounce: the joint one (its frame the first clip's), or the averaged distance and interval
    b = joint if joint is not None else called.bounce
    if args.report:
        from appliance.outputs.report import render_report

        render_report(called, frames, cals[shown], court.line_width_mm, court.contact_radius_mm,
                      court.ball_diameter_mm, args.report)
    verdict = fused.verdict if fused is not None else m_shown.verdict
    flight = joint if joint is not None else m_shown.bounce
    replay = (_replay(args.replay, flight, verdict, m_shown.reason, court, cfg, " + ".join(names), notes,
                      distance_mm=fused.distance_to_line_mm if fused else None, ci95_mm=fused.ci95_mm if fused else None)
              if args.replay else None)
    how = ("joint" if joint is not None else "one clip" if fused is None or len(fused.cameras) < 2
           else "disagree" if fused.reason else "average")
    if args.json:
        doc: dict[str, Any] = {
            "verdict": verdict,
            "bounce": None if fused is None else dict(bounce_json(b), **({"method": how} if how == "disagree" else {})),
            "bounces": [],
            "reason": fused.reason if fused is not None else m_shown.reason,
            "called_by": fused.cameras if fused is not None else [],
            "joint": joint is not None,
            "joint_refused": refused,
            "clips": [dict(m.to_json(), clip=str(c), calibration=str(cp), exposure=_exposure_json(e, m))
                      for c, cp, (m, _), e in zip(args.clip, args.calibration, measured, exposures)],
            "notes": notes,
            "replay": str(replay.path) if replay is not None else None,
        }
        print(json.dumps(doc))
        return EXIT_OK
    _print_notes(notes, replay)
    for n, (m, _) in zip(names, measured):
        own = _call_line(m.verdict, m.bounce) if m.bounce is not None else f"NO_BOUNCE: {m.reason}"
        print(f"  {n}: {own}")
    if fused is None:
        print(f"NO_BOUNCE: no clip shows a bounce ({'; '.join(f'{n}: {m.reason}' for n, (m, _) in zip(names, measured))})")
        return EXIT_OK
    line = _call_line(fused.verdict, b) + f", called by {' + '.join(fused.cameras)}: "
    line += {"joint": "one flight fitted to all their centres", "average": "their calls averaged",
             "disagree": "their calls contradict each other"}.get(how, "one clip")
    print(line + (f" ({refused})" if refused else "") + (f": {fused.reason}" if fused.reason else ""))
    return EXIT_OK


def _presses(clips: list[str], clocks: list[tuple[bytes, int] | None], press_ns: int | None) -> list[int | None]:
    """--press-ns on each clip's own frame times (`clocks`, from its .idx: where they start on the sensor clock)."""
    if press_ns is None:
        return [None] * len(clips)
    out: list[int | None] = []
    for c, clock in zip(clips, clocks):
        if clock is None:
            raise UsageError(f"--press-ns needs the .idx beside {c} (it puts the clip's frames on the sensor clock)",
                             hint="measure clips the daemon kept or courtside clip cut, with their .idx; or leave out --press-ns")
        out.append(int(press_ns) - clock[1])
    return out


def _sensor_clock(clip: str | Path) -> tuple[bytes, int] | None:
    """(boot id, sensor time of PTS 0) from the clip's .idx, or None without a readable one."""
    from appliance.recording.errors import RecordingError
    from appliance.recording.index import read_index

    idx = Path(clip).with_suffix(".idx")
    try:
        h = read_index(idx).header
    except (RecordingError, OSError):
        return None
    return bytes(h.boot_id), int(h.base_t_ns)


def _on_sensor_clock(m: Any, base_t_ns: int) -> Any:
    """The measurement with its times moved from the clip's own (PTS) onto the sensor clock."""
    def moved(b: Any) -> Any:
        return dataclasses.replace(b, t_ns=int(b.t_ns) + base_t_ns)

    obs = m.observations
    return dataclasses.replace(m, bounce=None if m.bounce is None else moved(m.bounce), bounces=[moved(b) for b in m.bounces],
                               observations=None if obs is None else dataclasses.replace(obs, t_ns=obs.t_ns + base_t_ns))


def _replay(path: str, b: Any, verdict: str, reason: str | None, court: Any, cfg: Any, clip_name: str, notes: list[str],
            distance_mm: float | None = None, ci95_mm: tuple[float, float] | None = None) -> Any:
    """The daemon's replay clip of the measured bounce `b` (outputs.replay), or None with a note;
    the distance and interval written on it are the call's (default: the bounce's own)."""
    if b is None:
        notes.append(f"no replay written: no bounce measured ({reason})")
        return None
    from appliance.outputs.replay import ReplaySettings, render_replay, replay_input

    d = b.distance_to_line_mm if distance_mm is None else distance_mm
    ci = b.ci95_mm if ci95_mm is None else ci95_mm
    inp = replay_input(b, verdict, d, ci, court.line_width_mm, court.ball_diameter_mm,
                       court.contact_radius_mm, title=f"COURTSIDE REPLAY  {clip_name}")
    return render_replay(inp, path, ReplaySettings.from_outputs(cfg.outputs if cfg is not None else None))
