"""The calls in an events.jsonl, each gathered from its lines: the press, the verdict, the kept
footage, the replay clip, a cancel, and any pruning of its files (outputs.retention). What
`courtside calls` shows a referee or a technician asked about a call days later."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from appliance.outputs.events import read_events, read_events_backwards
from appliance.outputs.retention import CALL_FILE


@dataclass
class Call:
    id: int
    trigger: dict[str, Any] | None = None  # the press, journalled when it arrived
    verdict: dict[str, Any] | None = None  # the last verdict line: a recovered call's supersedes NOT_MEASURED
    window: dict[str, Any] | None = None  # the footage kept beside it, with the command that measures it again
    replay: dict[str, Any] | None = None  # the replay / replay_failed line
    line_check: dict[str, Any] | None = None  # each camera's line against its calibration in this call's window
    cancels: list[dict[str, Any]] = field(default_factory=list)
    pruned: list[tuple[str, float | None]] = field(default_factory=list)  # (file name, wall time) deleted for room
    lines: list[dict[str, Any]] = field(default_factory=list)  # every line of events.jsonl about it, in order

    @property
    def wall_time(self) -> float | None:
        """When the button was pressed (wall clock), else when the verdict was written."""
        for line in (self.trigger, self.verdict):
            if line and isinstance(line.get("wall_time"), (int, float)):
                return float(line["wall_time"])
        return None

    @property
    def source(self) -> str:
        return str((self.trigger or self.verdict or {}).get("source") or "?")

    @property
    def cancelled(self) -> bool:
        return bool(self.cancels) or bool((self.verdict or {}).get("cancelled")) or \
            (self.verdict or {}).get("verdict") == "CANCELLED"

    def files(self) -> dict[str, list[str]]:
        """The call's files by kind (report, replay, footage: each camera's window, calibration:
        the copies it was measured with), as its lines name them."""
        v, w = self.verdict or {}, self.window or {}
        out: dict[str, list[str]] = {}
        if v.get("report"):
            out["report"] = [str(v["report"])]
        clip = (self.replay or {}).get("path") if (self.replay or {}).get("kind") == "replay" else None
        if clip:
            out["replay"] = [str(clip)]
        for kind, key in (("footage", "clips"), ("calibration", "calibrations")):
            if w.get(key):
                out[kind] = [str(p) for p in w[key].values()]
        return out


def gather_calls(events: Iterable[dict[str, Any]]) -> dict[int, Call]:
    """Every call named in the lines, by id, in the order the ids first appear."""
    calls: dict[int, Call] = {}

    def call(i: Any) -> Call | None:
        i = _call_id(i)
        return None if i is None else calls.setdefault(i, Call(i))

    for ev in events:
        kind = ev.get("kind")
        if kind == "pruned":
            for name in ev.get("files") or []:
                m = CALL_FILE.match(name) if isinstance(name, str) else None
                c = calls.get(int(m.group(1))) if m else None  # a call's files come after its lines
                if c is not None:
                    c.pruned.append((name, ev.get("wall_time")))
                    if not c.lines or c.lines[-1] is not ev:
                        c.lines.append(ev)
            continue
        c = call(ev.get("id"))
        if c is None:
            continue
        c.lines.append(ev)
        if kind == "trigger":
            c.trigger = ev
        elif kind == "verdict":
            c.verdict = ev
        elif kind == "window":
            c.window = ev
        elif kind in ("replay", "replay_failed"):
            c.replay = ev
        elif kind == "cancel":
            c.cancels.append(ev)
        elif kind == "line_check":
            c.line_check = ev
    return calls


# Reading from the end rests on one order: a call's lines all come after its press (the trigger
# line, journalled first), and the presses come in the order of their ids (each start goes on
# after the file's highest id). The last n presses found from the end therefore bound the lines of
# the last n calls; where the file has fewer presses, or none for the id asked, it is read whole.
def latest_calls(path: str | Path, n: int, block_bytes: int = 1 << 18) -> list[Call]:
    """The n calls of the highest numbers (all where n <= 0), oldest first, reading events.jsonl
    from its end only as far back as their presses."""
    if n <= 0:
        return sorted(gather_calls(read_events(path)).values(), key=lambda c: c.id)
    tail: list[dict[str, Any]] = []
    pressed: set[int] = set()
    for ev in read_events_backwards(path, block_bytes):
        tail.append(ev)
        if ev.get("kind") == "trigger" and _call_id(ev.get("id")) is not None:
            pressed.add(ev["id"])
            if len(pressed) >= n:
                break
    calls = sorted(gather_calls(reversed(tail)).values(), key=lambda c: c.id)
    if len(pressed) >= n:  # a line of an older call after these presses (a late replay clip) is left out
        calls = [c for c in calls if c.id >= min(pressed)]
    return calls[-n:]


def find_call(path: str | Path, call_id: int, block_bytes: int = 1 << 18) -> Call | None:
    """Everything about call `call_id`, reading events.jsonl from its end back to its press."""
    tail: list[dict[str, Any]] = []
    for ev in read_events_backwards(path, block_bytes):
        tail.append(ev)
        if ev.get("kind") == "trigger" and ev.get("id") == call_id:
            break
    return gather_calls(reversed(tail)).get(call_id)


def _call_id(i: Any) -> int | None:
    return i if isinstance(i, int) and not isinstance(i, bool) else None


def verdict_text(verdict: str, distance_mm: float) -> str:
    """`OUT by 12 mm`, as the console, the report and the replay clip write a call."""
    if verdict == "TOO_CLOSE_TO_CALL":
        return f"TOO CLOSE TO CALL ({distance_mm:+.0f} mm)"
    if verdict in ("IN", "OUT"):
        return f"{verdict} by {abs(distance_mm):.0f} mm"
    return verdict


def verdict_line(call_id: int, result: dict[str, Any]) -> str:
    """The call as the console announces it: `#12 OUT by 12 mm (95% +4..+20 mm, a+b)`."""
    verdict = str(result.get("verdict"))
    d = result.get("distance_to_line_mm")
    if d is None:
        return f"#{call_id} {verdict}" + (f": {result['reason']}" if result.get("reason") else "")
    ci = result.get("ci95_mm") or [None, None]
    text = f"#{call_id} {verdict_text(verdict, float(d))}"
    if ci[0] is not None:
        cams = "+".join(result.get("called_by") or []) or result.get("camera", "")
        text += f" (95% {ci[0]:+.0f}..{ci[1]:+.0f} mm, {cams})"
    if result.get("reason"):  # e.g. the cameras disagree
        text += f": {result['reason']}"
    return text


def call_line(c: Call) -> str:
    """One call in a list: its verdict line, and which of its files are there."""
    text = verdict_line(c.id, c.verdict) if c.verdict else f"#{c.id} not called yet"
    if c.cancelled:
        text += " CANCELLED"
    have, gone = [], []
    for kind, paths in c.files().items():
        if kind == "calibration":  # goes with the footage
            continue
        state = file_state(c, paths)
        (have if state == "here" else gone).append(kind if state == "here" else f"{kind} {state}")
    if have:
        text += "  [" + ", ".join(have) + "]"
    if gone:
        text += "  (" + ", ".join(gone) + ")"
    return text


def file_state(c: Call, paths: list[str]) -> str:
    """"here" when every one of the paths exists; else "pruned" (a pruned line names it: deleted
    to keep the directory under outputs.max_mb) or "missing" (deleted or moved by someone)."""
    absent = [p for p in paths if not Path(p).exists()]
    if not absent:
        return "here"
    pruned = {name for name, _ in c.pruned}
    return "pruned" if all(Path(p).name in pruned for p in absent) else "missing"
