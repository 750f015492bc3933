"""The `courtside measure` command that makes a trigger's call again from its clips, as the daemon
made it: the same calibrations, court settings and method, and the call on the last bounce
before the press (--press-ns: the trigger's t_trigger_ns, which each clip's .idx puts on its
frames). events.jsonl carries it for a kept window and for a trigger the daemon did not measure."""

from __future__ import annotations

import shlex
from typing import Sequence

from appliance.config import AnalysisConfig, Config


def measure_command(cfg: Config, clips: Sequence[str], calibrations: Sequence[str], press_ns: int,
                    report: str | None = None, replay: str | None = None) -> str:
    """Shell-quoted; `clips` and `calibrations` in the same order, one per camera. The analysis
    settings that change a call are given where the daemon's differ from the command's defaults
    (the detector's models, the refinement, the joint fit and its clock allowance), so the command
    needs no configuration file and a later change to it does not change the call."""
    court, an = cfg.court, cfg.analysis
    several = len(clips) > 1
    return ("courtside measure " + " ".join(shlex.quote(str(c)) for c in clips)
            + "".join(f" --calibration {shlex.quote(str(cal))}" for cal in calibrations)
            + f" --ball-diameter-mm {court.ball_diameter_mm:g} --line-width-mm {court.line_width_mm:g}"
            + f" --contact-radius-mm {court.contact_radius_mm:g} --line-touch {court.line_touch}"
            + f" --method {an.method} --press-ns {int(press_ns)}"
            + (f" --model {shlex.quote(an.model)}" if an.model else "")
            + (f" --centre-model {shlex.quote(an.centre_model)}" if an.centre_model else "")
            + ("" if an.refine_track else " --no-refine")
            + (" --no-joint-fit" if several and not an.joint_fit else "")
            + (f" --camera-sync-ms {an.camera_sync_ms:g}"
               if several and an.joint_fit and an.camera_sync_ms != AnalysisConfig.camera_sync_ms else "")
            + (f" --report {shlex.quote(str(report))}" if report else "")
            + (f" --replay {shlex.quote(str(replay))}" if replay else ""))
