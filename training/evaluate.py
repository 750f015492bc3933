"""Detection quality on held-out renders (seeds never used in training): WASB-style F1 and centre error.

Per frame the top-scoring detection is the detector's answer (as in TrackNet/WASB): a true positive
when it lies within `tol_px` of the truth, a false positive otherwise (and then the ball, if there
was one, is also missed). Centre RMSE is over true positives, of the detector network's centre and
of the centre network's second look at it (as the measurement looks at the tracked ball);
"unblurred" means the ball travels less than one pixel during the exposure.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from appliance.analysis.detector import BallDetector
from training.dataset import Clip, render_clip

EVAL_SEED0 = 1_000_000  # training uses seeds 0..clips-1


@dataclass
class Tally:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    sq_err: list[float] = field(default_factory=list)
    r_err: list[float] = field(default_factory=list)
    sq_err_second: list[float] = field(default_factory=list)  # the centre network's second look

    def add(self, other: "Tally") -> None:
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn
        self.sq_err += other.sq_err
        self.r_err += other.r_err
        self.sq_err_second += other.sq_err_second

    @property
    def precision(self) -> float:
        return self.tp / max(1, self.tp + self.fp)

    @property
    def recall(self) -> float:
        return self.tp / max(1, self.tp + self.fn)

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 0.0 if p + r == 0 else 2 * p * r / (p + r)

    @property
    def rmse_px(self) -> float:
        return float(np.sqrt(np.mean(self.sq_err))) if self.sq_err else float("nan")

    @property
    def rmse_second_px(self) -> float:
        return float(np.sqrt(np.mean(self.sq_err_second))) if self.sq_err_second else float("nan")

    @property
    def radius_mae_px(self) -> float:
        return float(np.mean(np.abs(self.r_err))) if self.r_err else float("nan")


@dataclass
class Report:
    overall: Tally
    unblurred: Tally
    by_blur: dict[str, Tally]
    by_distance: dict[str, Tally]
    frames: int


BLUR_BINS = ((0.0, 1.0, "<1 px"), (1.0, 4.0, "1-4 px"), (4.0, 1e9, ">=4 px"))
DIST_BINS = ((0.0, 5000.0, "<5 m"), (5000.0, 8000.0, "5-8 m"), (8000.0, 1e9, ">=8 m"))


def _bin(value: float, bins: tuple[tuple[float, float, str], ...]) -> str:
    for lo, hi, name in bins:
        if lo <= value < hi:
            return name
    return bins[-1][2]


def evaluate_clip(detector: BallDetector, clip: Clip, tol_px: float = 4.0) -> list[tuple[Tally, float, float]]:
    """Per scored frame: its tally, the ball's blur (px) and distance (mm). End frames are skipped
    (the detector needs a neighbour on each side)."""
    from appliance.analysis.centre import look_again

    dets = detector.detect(clip.frames)
    net = getattr(detector, "centre_net", None)
    out: list[tuple[Tally, float, float]] = []
    for i in range(1, len(clip.frames) - 1):
        t = Tally()
        truth = clip.centers[i]
        top = max(dets[i], key=lambda d: d.score) if dets[i] else None
        if truth is None:
            if top is not None:
                t.fp += 1
        elif top is None:
            t.fn += 1
        else:
            e = float(np.hypot(top.u - truth[0], top.v - truth[1]))
            if e <= tol_px:
                t.tp += 1
                t.sq_err.append(e * e)
                t.r_err.append(top.radius_px - float(clip.radii[i] or 0.0))
                if net is not None:
                    again = look_again(clip.frames, [top], net)[0]
                    t.sq_err_second.append(float((again.u - truth[0]) ** 2 + (again.v - truth[1]) ** 2))
            else:
                t.fp += 1
                t.fn += 1
        out.append((t, clip.blur_px[i], clip.distance_mm[i]))
    return out


def evaluate(detector: BallDetector, seeds: Iterable[int], n_frames: int = 12, h264_share: float = 0.5,
             preset: str | None = None, world_options: dict[str, object] | None = None) -> Report:
    """`preset` None: the wide random scenes; "begira"/"rally": the product's own worlds
    (`world_options`: make_world keywords, e.g. a camera view and size)."""
    rep = Report(Tally(), Tally(), {b[2]: Tally() for b in BLUR_BINS}, {b[2]: Tally() for b in DIST_BINS}, 0)
    for s in seeds:
        clip = render_clip(int(s), n_frames=n_frames, h264_share=h264_share, preset=preset, world_options=world_options)
        for t, blur, dist in evaluate_clip(detector, clip):
            rep.frames += 1
            rep.overall.add(t)
            if t.tp + t.fn == 0:
                continue  # no ball: counts overall only
            if blur < 1.0:
                rep.unblurred.add(t)
            rep.by_blur[_bin(blur, BLUR_BINS)].add(t)
            rep.by_distance[_bin(dist, DIST_BINS)].add(t)
    return rep


def format_report(rep: Report) -> str:
    lines = [f"frames {rep.frames}; RMSE px: the detector network's centre, then the centre network's second look at it",
             "group           n    P      R      F1     RMSE px  2nd look  radius MAE px"]

    def row(name: str, t: Tally) -> str:
        return (f"{name:<14} {t.tp + t.fn:>4}  {t.precision:.3f}  {t.recall:.3f}  {t.f1:.3f}  {t.rmse_px:7.3f}"
                f"  {t.rmse_second_px:8.3f}  {t.radius_mae_px:7.3f}")

    lines.append(row("all", rep.overall))
    lines.append(row("unblurred", rep.unblurred))
    for k, t in rep.by_blur.items():
        lines.append(row(f"blur {k}", t))
    for k, t in rep.by_distance.items():
        lines.append(row(f"dist {k}", t))
    return "\n".join(lines)


# --------------------------------------------------------------------------- tracked-point refinement
@dataclass
class CentreErrors:
    """Centre and radius errors of tracked points matched to the truth by frame."""

    err_px: list[float] = field(default_factory=list)
    r_err_px: list[float] = field(default_factory=list)

    def add(self, e: float, r: float) -> None:
        self.err_px.append(e)
        self.r_err_px.append(r)

    @property
    def n(self) -> int:
        return len(self.err_px)

    @property
    def rmse_px(self) -> float:
        return float(np.sqrt(np.mean(np.square(self.err_px)))) if self.err_px else float("nan")

    @property
    def radius_bias_px(self) -> float:
        return float(np.mean(self.r_err_px)) if self.r_err_px else float("nan")


@dataclass
class RefineReport:
    before: dict[str, CentreErrors]  # "all", "blur …", "dist …"
    after: dict[str, CentreErrors]
    blended: dict[str, CentreErrors]  # the measurement's centre: a share of before (measure.DETECTOR_CENTRE_SHARE*), the rest after
    seconds_per_point: float


def evaluate_refinement(detector: BallDetector, seeds: Iterable[int], n_frames: int = 30,
                        preset: str = "begira", tol_px: float = 4.0,
                        world_options: dict[str, object] | None = None) -> RefineReport:
    """Detect → track → the centre network's second look → refine_track on clips round-tripped at
    the recorder's encoder settings; errors of the tracked points before (the second look's
    centres, as the measurement has them) and after refinement. Points farther
    than tol_px from the truth are another object (not a centre error) and are left out of both.
    `world_options`: make_world keywords, as for evaluate (e.g. a shorter shutter)."""
    import dataclasses
    import time

    from appliance.analysis.centre import look_again
    from appliance.analysis.refine import refine_track
    from appliance.analysis.tracker import track_ball
    from training.dataset import recorder_x264_options

    from appliance.analysis.measure import DETECTOR_CENTRE_SHARE, DETECTOR_CENTRE_SHARE_NO_LIGHT

    keys = ["all"] + [f"blur {b[2]}" for b in BLUR_BINS] + [f"dist {b[2]}" for b in DIST_BINS]
    before = {k: CentreErrors() for k in keys}
    after = {k: CentreErrors() for k in keys}
    blended = {k: CentreErrors() for k in keys}
    spent, n_pts = 0.0, 0
    for s in seeds:
        clip = render_clip(int(s), n_frames=n_frames, h264_share=1.0, preset=preset, encoder=recorder_x264_options(),
                           world_options=world_options)
        t_ns = [int(round(k * 1e9 / 50.0)) for k in range(len(clip.frames))]
        track = track_ball(detector.detect(clip.frames), t_ns)
        if track is None:
            continue
        track = dataclasses.replace(track, points=look_again(clip.frames, track.points, getattr(detector, "centre_net", None)))
        t0 = time.perf_counter()
        K = clip.K
        ref = refine_track(clip.frames, track, clip.exposure_us, float(K[0, 0]), (float(K[0, 2]), float(K[1, 2])))
        spent += time.perf_counter() - t0
        n_pts += len(track.points)
        refined = {q.frame: q for q in ref.points}
        # as measure calls it: the share depends on whether the clip's light was judged
        mix = refine_track(clip.frames, track, clip.exposure_us, float(K[0, 0]), (float(K[0, 2]), float(K[1, 2])),
                           detector_share=DETECTOR_CENTRE_SHARE, detector_share_no_light=DETECTOR_CENTRE_SHARE_NO_LIGHT)
        mixed = {q.frame: q for q in mix.points}
        for q in track.points:
            truth = clip.centers[q.frame]
            if truth is None:
                continue
            e0 = float(np.hypot(q.u - truth[0], q.v - truth[1]))
            if e0 > tol_px:
                continue
            r = refined[q.frame]
            e1 = float(np.hypot(r.u - truth[0], r.v - truth[1]))
            m = mixed[q.frame]
            e2 = float(np.hypot(m.u - truth[0], m.v - truth[1]))
            rt = float(clip.radii[q.frame] or 0.0)
            for k in ("all", f"blur {_bin(clip.blur_px[q.frame], BLUR_BINS)}", f"dist {_bin(clip.distance_mm[q.frame], DIST_BINS)}"):
                before[k].add(e0, q.radius_px - rt)
                after[k].add(e1, r.radius_px - rt)
                blended[k].add(e2, r.radius_px - rt)
    return RefineReport(before, after, blended, spent / max(1, n_pts))


def format_refine_report(rep: RefineReport) -> str:
    lines = ["group          n   RMSE px before  after  blended   radius bias px before  after"]
    for k in rep.before:
        b, a, m = rep.before[k], rep.after[k], rep.blended[k]
        lines.append(f"{k:<12} {b.n:>4}   {b.rmse_px:8.3f}  {a.rmse_px:8.3f} {m.rmse_px:8.3f}   {b.radius_bias_px:+10.3f}  {a.radius_bias_px:+8.3f}")
    lines.append(f"refinement {rep.seconds_per_point * 1e3:.2f} ms per tracked point")
    return "\n".join(lines)
