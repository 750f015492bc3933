"""`courtside calls`: the calls of an events.jsonl gathered line by line, listed, and one shown whole."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from appliance.cli import main
from appliance.outputs.calls import find_call, gather_calls, latest_calls
from appliance.outputs.events import EventLog, read_events, read_events_backwards

WALL = 1_797_000_000.0


def _verdict(call: int, verdict: str, d_mm: float | None, **kw) -> dict:
    body = {"kind": "verdict", "id": call, "source": "button", "verdict": verdict, "wall_time": WALL + call + 1}
    if d_mm is not None:
        body.update(distance_to_line_mm=d_mm, ci95_mm=[d_mm - 8, d_mm + 8], called_by=["a", "b"], camera="a",
                    cameras=[{"camera": "a", "frames": 175, "verdict": verdict,
                              "bounce": {"distance_to_line_mm": d_mm + 1, "ci95_mm": [d_mm - 9, d_mm + 11]}},
                             {"camera": "b", "frames": 175, "verdict": "NO_BOUNCE", "reason": "ball out of view"}],
                    timings_ms={"trigger_to_verdict": 1840.0})
    return {**body, **kw}


def _season(d: Path) -> None:
    log = EventLog(d)
    for call in (1, 2, 3, 4):
        log.append({"kind": "trigger", "id": call, "source": "console" if call == 2 else "button", "wall_time": WALL + call,
                    "t_trigger_ns": 10**12 * call})
    for call, verdict, d_mm in ((1, "OUT", 12.4), (2, "IN", -30.0)):
        clips = {cam: str(d / f"{call:06d}_{cam}.ts") for cam in "ab"}
        cals = {cam: str(d / f"{call:06d}_{cam}.calibration.json") for cam in "ab"}
        for path in [*clips.values(), *cals.values()]:
            Path(path).write_text("x")
        report = d / f"{call:06d}_report.png"
        report.write_text("png")
        # #1 as the daemon writes it now (press -> verdict by the supervisor's clock), #2 as before
        log.append(_verdict(call, verdict, d_mm, report=str(report), **({"press_to_verdict_s": 2.31} if call == 1 else {})))
        log.append({"kind": "window", "id": call, "clips": clips, "calibrations": cals,
                    "measure": f"courtside measure {clips['a']} {clips['b']} --calibration {cals['a']} "
                               f"--calibration {cals['b']} --press-ns {10**12 * call}"})
    (d / "000001_replay.mp4").write_text("mp4")
    log.append({"kind": "replay", "id": 1, "path": str(d / "000001_replay.mp4")})
    log.append({"kind": "replay_failed", "id": 2, "error": "renderer died", "remake": "courtside measure … --replay r.mp4"})
    log.append({"kind": "cancel", "id": 2, "source": "button"})
    log.append(_verdict(3, "NOT_MEASURED", None, reason="daemon_stopped", hint="stopped; by hand: courtside clip a …"))
    log.append(_verdict(3, "IN", -80.0, recovered=True))  # measured by the next start: it supersedes the line above
    # the oldest call's footage made room (outputs.retention); #2's report was deleted by someone
    for name in ("000001_a.ts", "000001_b.ts", "000001_a.calibration.json", "000001_b.calibration.json"):
        (d / name).unlink()
    log.append({"kind": "pruned", "calls": [1], "wall_time": WALL + 100,
                "files": ["000001_a.ts", "000001_b.ts", "000001_a.calibration.json", "000001_b.calibration.json"]})
    (d / "000002_report.png").unlink()


def test_the_lines_of_each_call_are_gathered_and_a_later_verdict_supersedes_an_earlier(tmp_path: Path) -> None:
    _season(tmp_path)
    calls = gather_calls(read_events(tmp_path))
    assert list(calls) == [1, 2, 3, 4]
    assert calls[3].verdict["verdict"] == "IN" and calls[3].verdict["recovered"]
    assert calls[2].cancelled and not calls[1].cancelled and calls[2].source == "console"
    assert [name for name, _ in calls[1].pruned] == ["000001_a.ts", "000001_b.ts", "000001_a.calibration.json",
                                                     "000001_b.calibration.json"]
    assert calls[4].verdict is None and calls[4].wall_time == WALL + 4


def test_the_list_says_each_call_and_which_of_its_files_are_there(tmp_path: Path, capsys) -> None:
    _season(tmp_path)
    assert main(["calls", "--dir", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4
    assert lines[0].endswith("#1 OUT by 12 mm (95% +4..+20 mm, a+b)  [report, replay]  (footage pruned)")
    assert lines[1].endswith("#2 IN by 30 mm (95% -38..-22 mm, a+b) CANCELLED  [footage]  (report missing)")
    assert lines[2].endswith("#3 IN by 80 mm (95% -88..-72 mm, a+b)") and "button" in lines[2]
    assert lines[3].endswith("#4 not called yet")
    assert main(["calls", "--dir", str(tmp_path), "--last", "2"]) == 0
    assert [line[-17:] for line in capsys.readouterr().out.splitlines()][-1].endswith("#4 not called yet")


def test_one_call_shown_whole_with_its_cameras_files_and_the_command_that_makes_it_again(tmp_path: Path, capsys) -> None:
    _season(tmp_path)
    assert main(["calls", "--dir", str(tmp_path), "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "#1 OUT by 12 mm (95% +4..+20 mm, a+b)"
    assert out[1].startswith("  pressed ") and out[1].endswith("(button), called 2.3 s later")
    assert "  camera a: 175 frames, OUT +13.4 mm (95% +3.4..+23.4)" in out
    assert "  camera b: 175 frames, NO_BOUNCE: ball out of view" in out
    assert f"  footage: {tmp_path}/000001_a.ts, {tmp_path}/000001_b.ts  (pruned)" in out
    assert out[-1].startswith("  measure it again: courtside measure ") and out[-1].endswith("(its footage is pruned)")

    assert main(["calls", "--dir", str(tmp_path), "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "  cancelled from the button" in out
    assert out[1].endswith("(console), measured in 1.8 s")  # an older line: the analysis's own time
    assert "  replay clip not made: renderer died; make it with: courtside measure … --replay r.mp4" in out
    assert f"  report: {tmp_path}/000002_report.png  (missing)" in out

    assert main(["calls", "--dir", str(tmp_path), "3"]) == 0
    assert "by the daemon's next start" in capsys.readouterr().out
    assert main(["calls", "--dir", str(tmp_path), "3", "--json"]) == 0
    lines = json.loads(capsys.readouterr().out)  # its own lines of events.jsonl, in order
    assert [(x["kind"], x.get("verdict")) for x in lines] == [("trigger", None), ("verdict", "NOT_MEASURED"), ("verdict", "IN")]


def test_an_unknown_call_or_directory_is_a_usage_error_with_what_to_do(tmp_path: Path, capsys) -> None:
    _season(tmp_path)
    assert main(["calls", "--dir", str(tmp_path), "9"]) == 2
    assert "no call #9" in capsys.readouterr().err
    assert main(["calls", "--dir", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "no events.jsonl in" in err and "--dir" in err


@pytest.mark.parametrize("garbage", ['{"kind": "verdict", "id": "7"}', '{"kind": "pruned", "files": ["x_a.ts", 5]}',
                                     '{"kind": "window"}', "[1, 2]"])
def test_lines_another_tool_or_version_wrote_do_not_break_the_list(tmp_path: Path, capsys, garbage: str) -> None:
    _season(tmp_path)
    with open(tmp_path / "events.jsonl", "a") as f:
        f.write(garbage + "\n")
    assert main(["calls", "--dir", str(tmp_path)]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 4


def test_a_call_exported_for_an_appeal_takes_its_files_its_lines_and_a_command_on_the_copies(tmp_path: Path, capsys) -> None:
    import shlex

    from appliance.cli import build_parser

    out = tmp_path / "out"
    out.mkdir()
    _season(out)
    stick = tmp_path / "stick" / "call2"
    assert main(["calls", "--dir", str(out), "2", "--export", str(stick)]) == 0
    said = capsys.readouterr().out.splitlines()
    assert said[0] == f"#2 exported to {stick}"
    assert f"  report: {out}/000002_report.png is not there (missing)" in said
    assert sorted(p.name for p in stick.iterdir()) == ["000002_a.calibration.json", "000002_a.ts", "000002_b.calibration.json",
                                                        "000002_b.ts", "events.jsonl"]
    kinds = [e["kind"] for e in read_events(stick)]
    assert kinds == ["trigger", "verdict", "window", "replay_failed", "cancel"]
    # the copied lines name the copies: the exported directory stands on its own
    assert main(["calls", "--dir", str(stick), "2"]) == 0
    shown = capsys.readouterr().out
    assert f"  footage: {stick}/000002_a.ts, {stick}/000002_b.ts\n" in shown and str(out) not in shown.replace(
        f"{out}/000002_report.png", "")
    command = said[-1].removeprefix("  measure it again: ")
    args = build_parser("measure").parse_args(shlex.split(command)[1:])
    assert args.clip == [str(stick / "000002_a.ts"), str(stick / "000002_b.ts")] and args.press_ns == 2 * 10**12
    assert args.calibration == [str(stick / "000002_a.calibration.json"), str(stick / "000002_b.calibration.json")]

    # the oldest call's footage was pruned: its pictures go, with no command that cannot run
    assert main(["calls", "--dir", str(out), "1", "--export", str(tmp_path / "call1")]) == 0
    said = capsys.readouterr().out
    assert "is not there (pruned)" in said and "measure it again" not in said
    assert [e["kind"] for e in read_events(tmp_path / "call1")][-1] == "pruned"
    # never into a directory that holds something, nor without a call
    assert main(["calls", "--dir", str(out), "2", "--export", str(stick)]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert main(["calls", "--dir", str(out), "--export", str(tmp_path / "x")]) == 2


# --------------------------------------------------------------------------- reading from the end
def _write_lines(path: Path, lines: list[str], end_newline: bool) -> None:
    path.write_bytes(("\n".join(lines) + ("\n" if end_newline else "")).encode())


_LINE = st.one_of(
    st.dictionaries(st.sampled_from(["kind", "id", "note"]), st.one_of(st.integers(0, 9), st.text(max_size=6)), max_size=3)
    .map(lambda d: json.dumps(d, ensure_ascii=False)),
    st.sampled_from(["", "   ", "{torn", "[1, 2]", "\u00e9\u00e9\u00e9 not json", '{"kind": "tr\u00e9", "id": 3}']),
)


@settings(max_examples=150, deadline=None)
@given(lines=st.lists(_LINE, max_size=30), end_newline=st.booleans(), block=st.integers(1, 64))
def test_read_backwards_gives_the_lines_of_the_forward_reading_last_first(tmp_path_factory, lines, end_newline, block) -> None:
    # blocks as short as a byte cut lines and multi-byte characters anywhere
    path = tmp_path_factory.mktemp("ev") / "events.jsonl"
    _write_lines(path, lines, end_newline)
    assert list(read_events_backwards(path, block_bytes=block)) == list(read_events(path))[::-1]


def _calls_log(rng, n_calls: int) -> list[dict]:
    """A season's lines in the daemon's order: each press journalled first, its lines after it, some
    of an earlier call late (a replay rendered after the next press, a recovered verdict after a
    restart, its files pruned), lines of no call between (line checks), a verdict whose press could
    not be journalled."""
    out: list[dict] = []
    open_calls: list[int] = []
    for call in range(1, n_calls + 1):
        if rng.random() < 0.9:
            out.append({"kind": "trigger", "id": call, "source": "button", "wall_time": WALL + call})
        open_calls.append(call)
        for _ in range(rng.randrange(3)):
            out.append({"kind": "line_check", "cameras": {}})
        while open_calls and rng.random() < 0.7:
            c = open_calls.pop(rng.randrange(len(open_calls)))
            out.append({"kind": "verdict", "id": c, "verdict": rng.choice(["IN", "OUT", "NOT_MEASURED"]),
                        "distance_to_line_mm": float(c)})
            if rng.random() < 0.5:
                out.append({"kind": "replay", "id": c, "path": f"{c:06d}_replay.mp4"})
        if rng.random() < 0.2 and call > 2:
            old = rng.randrange(1, call)
            out.append({"kind": "pruned", "calls": [old], "files": [f"{old:06d}_replay.mp4"]})
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), n_calls=st.integers(0, 25), last=st.integers(0, 30), block=st.sampled_from([7, 64, 1 << 18]))
def test_the_latest_calls_and_one_call_read_from_the_end_are_those_of_the_whole_file(tmp_path_factory, seed, n_calls, last,
                                                                                    block) -> None:
    import random

    d = tmp_path_factory.mktemp("season")
    _write_lines(d / "events.jsonl", [json.dumps(ev) for ev in _calls_log(random.Random(seed), n_calls)], True)
    whole = gather_calls(read_events(d))
    def same(a, b) -> bool:
        return a.id == b.id and a.lines == b.lines and a.verdict == b.verdict and a.pruned == b.pruned

    by_id = sorted(whole.values(), key=lambda c: c.id)
    got, want = latest_calls(d / "events.jsonl", last, block), by_id[-last:] if last else by_id
    assert [c.id for c in got] == [c.id for c in want]
    assert all(same(a, b) for a, b in zip(got, want))
    for call_id in list(whole)[-3:] + [n_calls + 5]:
        one = find_call(d / "events.jsonl", call_id, block)
        assert (one is None) == (call_id not in whole)
        if one is not None:
            assert same(one, whole[call_id])


def test_the_latest_calls_of_a_season_read_only_the_tail(tmp_path: Path, monkeypatch) -> None:
    log = EventLog(tmp_path)
    for call in range(1, 301):
        log.append({"kind": "trigger", "id": call, "wall_time": WALL + call})
        log.append(_verdict(call, "IN", -20.0))
    opened: list[int] = []
    from appliance.outputs import calls as calls_mod

    real = calls_mod.read_events  # the whole file, from its start
    monkeypatch.setattr(calls_mod, "read_events", lambda *a, **k: opened.append(1) or real(*a, **k))
    parsed = 0
    real_loads = json.loads

    def counting(s, *a, **k):
        nonlocal parsed
        parsed += 1
        return real_loads(s, *a, **k)

    monkeypatch.setattr("appliance.outputs.events.json.loads", counting)
    assert [c.id for c in latest_calls(tmp_path / "events.jsonl", 5)] == [296, 297, 298, 299, 300]
    assert not opened and parsed <= 12  # not the 600 lines of the whole file
    parsed = 0
    assert find_call(tmp_path / "events.jsonl", 299).verdict["verdict"] == "IN" and parsed <= 6
