"""One trigger's work, run inside the analysis process: extract the window from every camera on the
line (what is recorded at once, the "after" part as it is recorded), measure each, pick the call,
write the report, then ask for the replay clip and keep the window's footage. Yields messages for
the supervisor (see analysis_worker), and a "replay_request" that the analysis process hands to its
replay renderer (replay_worker)."""

from __future__ import annotations

import logging
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from appliance.config import CameraConfig, Config
from appliance.daemon.analysis_worker import AnalysisJob
from appliance.daemon.commands import measure_command
from appliance.daemon.fusion import CameraBounce, as_called, call_cameras, shown_camera
from appliance.errors import CourtsideError
from appliance.log import log_event

log = logging.getLogger("courtside.daemon.pipeline")

RECORD_WAIT_EXTRA_S = 3.0  # beyond after_s: encoder lag, a reopening camera


class NothingRecorded(CourtsideError):
    """No camera had recorded the moment of the trigger."""


_calibrations: dict[str, tuple[float, Any]] = {}
_detector: Any = None
_detector_lock = threading.Lock()


def _calibration(cam: CameraConfig) -> Any:
    from appliance.analysis.calibration import load_calibration

    path = Path(cam.calibration)
    mtime = path.stat().st_mtime if path.exists() else -1.0
    cached = _calibrations.get(cam.calibration)
    if cached is None or cached[0] != mtime:
        _calibrations[cam.calibration] = (mtime, load_calibration(path))
    return _calibrations[cam.calibration][1]


def _get_pool(cfg: Config) -> Any:
    """The worker processes of the track refinement (analysis.fit_processes), shared by triggers."""
    if not cfg.analysis.refine_track or cfg.analysis.fit_processes == 1:
        return None
    from appliance.analysis.fitpool import shared_pool

    return shared_pool(cfg.analysis.fit_processes)


def detector_for(cfg: Config) -> Any:
    """A ball detector (and its centre network) as the config's [analysis] names them."""
    from appliance.analysis.detector import BallDetector

    return BallDetector(cfg.analysis.model or None, threads=cfg.analysis.threads,
                        centre_model_path=cfg.analysis.centre_model or None)


def _get_detector(cfg: Config) -> Any:
    global _detector
    with _detector_lock:  # the cameras' measuring threads ask for it at once
        if _detector is None:
            _detector = detector_for(cfg)
        return _detector


def warm_up(cfg: Config) -> None:
    """Load the detector and the measurement code, start the fit pool and run a practice
    measurement before the first trigger needs them. A missing model is not an error here: the
    trigger reports it, with its hint."""
    from appliance.analysis import measure  # noqa: F401  (imports the fit and the tracker)
    from appliance.analysis.detector import ModelError
    from appliance.analysis.warmup import practice
    from appliance.recording import reader  # noqa: F401

    t0 = time.perf_counter()
    pool = _get_pool(cfg)
    if pool is not None:
        pool.warm_up()
    try:
        detector = _get_detector(cfg)
    except ModelError as exc:
        log_event(log, "detector_not_loaded", logging.WARNING, error=exc.message)
        return
    for cam in cfg.cameras:
        if cam.calibration and Path(cam.calibration).exists():
            try:
                _calibration(cam)
            except CourtsideError:
                pass  # reported when a trigger needs it
    # One practice measurement (per image size) so that the first trigger runs as fast as the rest.
    for w, h in sorted({(c.width, c.height) for c in cfg.cameras if c.calibration}):
        practice(detector, pool, w, h, refine=cfg.analysis.refine_track)
    log_event(log, "analysis_warm", ms=round((time.perf_counter() - t0) * 1e3, 1))


def _measure_camera(cfg: Config, cam: CameraConfig, job: AnalysisJob, detector: Callable[[], Any]) -> dict[str, Any]:
    from appliance.analysis.measure import CourtGeometry
    from appliance.analysis.streaming import detect_while_decoding
    from appliance.recording.reader import FollowState, follow_extract

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    t_from, t_to = job.window_ns
    # The window's frames are detected while they decode (the detection is the same either way),
    # from the press on: what is recorded of the window decodes while its "after" part records.
    # Without a calibration nothing is measured: the frames are only counted.
    follow = FollowState()
    frames_in = follow_extract(cfg.recording.dir, cam.name, t_from, t_to, job.after_s + RECORD_WAIT_EXTRA_S, follow)
    if cam.calibration:
        cal = _calibration(cam)
        decoded, detections = detect_while_decoding(frames_in, detector(), lambda d: d.gray, timings, "extract",
                                                    check_first=lambda g: cal.check_image_size(g.shape[1], g.shape[0]))
    else:
        t1 = time.perf_counter()
        decoded, detections = list(frames_in), []
        timings["extract"] = (time.perf_counter() - t1) * 1e3
    timings["wait_recorded"] = follow.waited_ms  # overlapped with the decoding of what was there
    recorded = follow.complete
    frames = [d.gray for d in decoded]
    t_ns = [int(d.record.t_ns) for d in decoded]
    # Each frame's own shutter, as the index recorded it (a console `shutter` applies mid-window):
    # the track refinement models the ball's blur as velocity × exposure.
    exposure_us = [float(d.record.exposure_us) for d in decoded]
    out: dict[str, Any] = {"camera": cam.name, "frames": len(frames), "complete": bool(recorded),
                           "t_first_ns": t_ns[0] if t_ns else None, "t_last_ns": t_ns[-1] if t_ns else None}
    if not frames:
        out.update(verdict="NOT_MEASURED", reason=f"camera {cam.name} recorded nothing of this moment",
                   timings_ms=timings)
        return out
    if not cam.calibration:
        out.update(verdict="NOT_CALIBRATED", reason=f"camera {cam.name} has no calibration", timings_ms=timings)
        return out
    court = CourtGeometry.from_config(cfg.court)
    exposures = _usable_exposures(exposure_us) if cfg.analysis.refine_track else None
    m = measure_window(frames, t_ns, exposures, cal, court, cfg.analysis.method, detector(), job.t_trigger_ns, timings,
                       pool=_get_pool(cfg), detections=detections)
    out["refined"] = "refine" in timings
    timings["total"] = (time.perf_counter() - t0) * 1e3
    out.update(m.to_json())
    out["timings_ms"] = {k: round(v, 1) for k, v in timings.items()}
    out["_m"] = m
    out["_frames"] = frames
    out["_cal"] = cal
    return out


def measure_window(frames: list[np.ndarray], t_ns: list[int], exposure_us: list[float] | None, cal: Any,
                   court: Any, method: str, detector: Any, t_press_ns: int, timings: dict[str, float],
                   pool: Any = None, detections: list[list[Any]] | None = None) -> Any:
    """Measure a trigger's window with the call on the last bounce before the press
    (measure.measure_before_press), detecting the frames first unless `detections` are given."""
    from appliance.analysis.measure import measure_before_press

    h, w = frames[0].shape[:2]
    cal.check_image_size(w, h)
    if detections is None:
        t0 = time.perf_counter()
        detections = detector.detect(frames)
        timings["detect"] = (time.perf_counter() - t0) * 1e3
    return measure_before_press(detections, t_ns, cal, court, method, t_press_ns, timings,
                                frames=frames, exposure_us=exposure_us, pool=pool,
                                centre_net=getattr(detector, "centre_net", None))


def _usable_exposures(exposure_us: list[float]) -> list[float] | None:
    """The per-frame exposures; a frame whose record lacks one (repair may write 0) takes the
    median of the others. None when no record has one: the refinement is then skipped."""
    e = np.asarray(exposure_us, float)
    ok = np.isfinite(e) & (e > 0)
    if not ok.any():
        return None
    return np.where(ok, e, float(np.median(e[ok]))).tolist()


def run_job(job: AnalysisJob, cfg: Config) -> Iterator[dict[str, Any]]:
    from appliance.analysis.detector import ModelError
    from appliance.analysis.measure import bounce_json

    t0 = time.perf_counter()
    cams = [c for c in cfg.cameras if c.name in job.cameras]

    def one(cam: CameraConfig) -> dict[str, Any]:
        try:
            return _measure_camera(cfg, cam, job, lambda: _get_detector(cfg))
        except ModelError:
            raise  # no model, no measurement on any camera: the job fails saying so
        except CourtsideError as exc:
            log_event(log, "camera_not_measured", logging.WARNING, id=job.id, camera=cam.name, error=str(exc))
            return {"camera": cam.name, "verdict": "NOT_MEASURED", "reason": exc.message}

    # The cameras' windows are measured side by side: one camera's fits run on the pool while the
    # next one's window decodes. The detector and the pool serve both threads.
    if len(cams) > 1:
        with ThreadPoolExecutor(len(cams), thread_name_prefix="measure") as ex:
            per_camera = list(ex.map(one, cams))
    else:
        per_camera = [one(cam) for cam in cams]
    if not any(r.get("frames") for r in per_camera):
        raise NothingRecorded(f"no camera had recorded the moment of trigger #{job.id}",
                              hint="check `courtside status`: are the cameras streaming?")
    shown = shown_camera([r.get("_m") for r in per_camera])
    chosen = per_camera[shown] if shown is not None else next((r for r in per_camera if r.get("frames")), per_camera[0])
    out_dir = Path(job.out_dir)
    stem = f"{job.id:06d}"
    fused, joint, joint_refused = call_cameras(
        [CameraBounce(r["camera"], r["_m"], r["_cal"]) for r in per_camera if r.get("_m") is not None],
        cfg.court.line_width_mm, cfg.court.contact_radius_mm, cfg.court.line_touch, cfg.court.ball_diameter_mm / 2.0,
        cfg.analysis.camera_sync_ms * 1e-3 if cfg.analysis.joint_fit else None, id=job.id)
    result: dict[str, Any] = {
        "verdict": fused.verdict if fused else chosen.get("verdict"),
        "camera": chosen.get("camera"),  # the most certain camera: its report and trajectory are shown
        "called_by": fused.cameras if fused else [],
        "reason": fused.reason if fused else chosen.get("reason"),
        "bounce": bounce_json(joint) if joint is not None else chosen.get("bounce"),  # each camera's own: in "cameras"
        "distance_to_line_mm": round(fused.distance_to_line_mm, 2) if fused else None,
        "ci95_mm": [round(fused.ci95_mm[0], 2), round(fused.ci95_mm[1], 2)] if fused else None,
        "joint": joint is not None,  # one flight fitted to every camera's centres (else their calls averaged)
        "joint_refused": joint_refused,  # why two cameras' calls were averaged instead
        "cameras": [{k: v for k, v in r.items() if not k.startswith("_")} for r in per_camera],
        "timings_ms": dict(chosen.get("timings_ms") or {}),
        "report": None,
        "replay": None,
    }
    m = chosen.get("_m")
    if m is not None and cfg.outputs.report:
        from appliance.outputs.report import render_report

        t1 = time.perf_counter()
        path = out_dir / f"{stem}_report.png"
        try:
            render_report(as_called(m, joint, fused), chosen["_frames"], chosen["_cal"], cfg.court.line_width_mm,
                          cfg.court.contact_radius_mm, cfg.court.ball_diameter_mm, out_path=path)
            result["report"] = str(path)
        except Exception as exc:  # the verdict matters more than its picture
            log.warning("report_failed", exc_info=True, extra={"id_": job.id})
            result["report_error"] = str(exc)
        result["timings_ms"]["report"] = round((time.perf_counter() - t1) * 1e3, 1)
    replay_path = out_dir / f"{stem}_replay.mp4"
    from appliance.outputs.replay import ReplaySettings, has_flight, replay_input

    flight = joint if joint is not None else (m.bounce if m is not None else None)  # the joint flight is the surer
    want_replay = cfg.outputs.replay and flight is not None and has_flight(flight)
    if want_replay:
        result["replay"] = str(replay_path)  # written next; the file appears complete or not at all
    result["timings_ms"]["trigger_to_verdict"] = round((time.perf_counter() - t0) * 1e3, 1)
    yield {"stage": "measured", "result": result}
    if want_replay:
        ci = result["ci95_mm"]
        seen_by = "+".join(result["called_by"]) if joint is not None else chosen.get("camera")
        inp = replay_input(flight, str(result["verdict"]), float(result["distance_to_line_mm"]), (ci[0], ci[1]),
                           cfg.court.line_width_mm, cfg.court.ball_diameter_mm, cfg.court.contact_radius_mm,
                           title=f"COURTSIDE REPLAY #{job.id}  {seen_by}")  # the call, as announced
        s = ReplaySettings.from_outputs(cfg.outputs)
        # What to render, not the rendering: the analysis process hands it to the replay renderer
        # (replay_worker) and serves the next trigger meanwhile.
        yield {"stage": "replay_request", "input": inp, "path": str(replay_path), "settings": s}
    lines = check_lines(cfg, job, per_camera) if cfg.analysis.line_moved_mm > 0 else None
    if lines and lines["cameras"]:
        yield lines
    if cfg.outputs.keep_window:
        yield keep_window(cfg, job, [r["camera"] for r in per_camera if r.get("frames")], out_dir, stem)


IDLE_CHECK_WINDOW_S = 2.5  # of recording the idle line check looks at: players walk out of its median
IDLE_CHECK_KEYFRAMES = 5  # its frames: the window grows to hold this many at a longer recording.gop_s
IDLE_CHECK_LAG_S = 1.0  # behind the live edge, so the window is on disk


def check_recorded_lines(cfg: Config, stop: Callable[[], bool] = lambda: False) -> dict[str, Any] | None:
    """The "line_check" message of the live recording between calls (no call id): the keyframes of
    each calibrated camera's last IDLE_CHECK_WINDOW_S, as check_lines looks at a call's window. `stop()` true
    before a camera: the rest wait for the next time (a trigger came in). None: nothing to check."""
    from appliance.analysis.line_check import check_line
    from appliance.errors import CourtsideError
    from appliance.recording.reader import iter_extract
    from drivers.base import monotonic_ns

    t0 = time.perf_counter()
    cams: dict[str, Any] = {}
    span_s = max(IDLE_CHECK_WINDOW_S, IDLE_CHECK_KEYFRAMES * cfg.recording.gop_s)
    for cam in cfg.cameras:
        if not cam.calibration or stop():
            continue
        t_to = monotonic_ns() - int(IDLE_CHECK_LAG_S * 1e9)
        try:
            cal = _calibration(cam)
            # the window's keyframes (one per recording.gop_s) are the frames the check takes the
            # median of: decoding the ~120 frames between them cost ~0.5 s of CPU a 720p camera
            frames = [d.gray for d in iter_extract(cfg.recording.dir, cam.name, t_to - int(span_s * 1e9), t_to,
                                                   keyframes_only=True)]
            cal.check_image_size(frames[0].shape[1], frames[0].shape[0])
            cams[cam.name] = check_line(cal, frames, cfg.court.line_width_mm).to_json()
        except CourtsideError as exc:  # nothing recorded yet, a calibration that cannot be used (said elsewhere)
            log_event(log, "line_check_skipped", camera=cam.name, reason=exc.message)
        except Exception:
            log.warning("line_check_failed", exc_info=True)
    if not cams:
        return None
    return {"stage": "line_check", "cameras": cams, "limit_mm": cfg.analysis.line_moved_mm, "wall_time": time.time(),
            "ms": round((time.perf_counter() - t0) * 1e3, 1)}


def check_lines(cfg: Config, job: AnalysisJob, per_camera: list[dict[str, Any]]) -> dict[str, Any]:
    """The "line_check" message: for each camera that recorded the window, how far the painted line
    lies from where its calibration puts it (line_check), after the call is out. A camera knocked
    since its calibration moves every call by about that much."""
    from appliance.analysis.line_check import check_line

    t0 = time.perf_counter()
    cams: dict[str, Any] = {}
    for r in per_camera:
        if r.get("_cal") is None or not r.get("_frames"):
            continue
        try:
            cams[r["camera"]] = check_line(r["_cal"], r["_frames"], cfg.court.line_width_mm).to_json()
        except Exception as exc:  # the call is out: a check that breaks is logged, never the job's error
            log.warning("line_check_failed", exc_info=True, extra={"id_": job.id})
            cams[r["camera"]] = {"error": repr(exc)}
    return {"stage": "line_check", "cameras": cams, "limit_mm": cfg.analysis.line_moved_mm,
            "ms": round((time.perf_counter() - t0) * 1e3, 1)}


def keep_window(cfg: Config, job: AnalysisJob, cameras: list[str], out_dir: Path, stem: str) -> dict[str, Any]:
    """The "window" message: the trigger's window of each camera that recorded it, remuxed from
    the recording into out_dir (STEM_CAM.ts and its .idx, which holds every frame's sensor time
    and shutter), with a copy of the calibration it was measured with (STEM_CAM.calibration.json),
    and the command that measures them again as the daemon did (the call on the last bounce before
    the press, --press-ns on the sensor clock the .idx keeps). The recording ring prunes by age
    and size; these files are the call's evidence after it has. A camera whose window cannot be
    kept (a full disk, a corrupt segment) is named in "errors"; the call stands either way."""
    from appliance.recording.clip import write_clip

    t0 = time.perf_counter()
    t_from, t_to = job.window_ns
    clips: dict[str, str] = {}
    calibrations: dict[str, str] = {}
    errors: dict[str, str] = {}
    for cam in cfg.cameras:
        if cam.name not in cameras:
            continue
        clip = out_dir / f"{stem}_{cam.name}.ts"
        try:
            write_clip(cfg.recording.dir, cam.name, t_from, t_to, clip)
            clips[cam.name] = str(clip)
            if cam.calibration:
                kept = out_dir / f"{stem}_{cam.name}.calibration.json"
                shutil.copyfile(cam.calibration, kept)
                calibrations[cam.name] = str(kept)
        except CourtsideError as exc:
            errors[cam.name] = exc.message
        except OSError as exc:
            errors[cam.name] = f"{exc.strerror or exc}: {exc.filename or clip}"
        except Exception as exc:  # the call is out already: a failure here must not turn it into an error
            log.warning("window_clip_failed", exc_info=True, extra={"id_": job.id})
            errors[cam.name] = repr(exc)
    msg: dict[str, Any] = {"stage": "window", "clips": clips, "calibrations": calibrations}
    measured = [c for c in clips if c in calibrations]
    if measured:
        msg["measure"] = measure_command(cfg, [clips[c] for c in measured], [calibrations[c] for c in measured],
                                         job.t_trigger_ns)
    if errors:
        msg["errors"] = errors
        log_event(log, "window_not_kept", logging.WARNING, id=job.id, errors=errors)
    msg["ms"] = round((time.perf_counter() - t0) * 1e3, 1)
    return msg
