"""outputs.retention: the outputs directory kept under outputs.max_mb, the oldest calls' footage first."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from appliance.outputs.retention import prune_outputs

KB = 1024


def _call(d: Path, call: int, footage_kb: int = 40, report_kb: int = 5, replay_kb: int = 5, cams: str = "ab") -> None:
    for cam in cams:
        (d / f"{call:06d}_{cam}.ts").write_bytes(b"\0" * (footage_kb * KB))
        (d / f"{call:06d}_{cam}.idx").write_bytes(b"\0" * KB)
        (d / f"{call:06d}_{cam}.calibration.json").write_text("{}")
    (d / f"{call:06d}_report.png").write_bytes(b"\0" * (report_kb * KB))
    (d / f"{call:06d}_replay.mp4").write_bytes(b"\0" * (replay_kb * KB))


def _names(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


def _size(d: Path) -> int:
    return sum(p.stat().st_size for p in d.iterdir())


def test_under_the_limit_or_without_one_nothing_is_deleted(tmp_path: Path) -> None:
    for call in (1, 2, 3):
        _call(tmp_path, call)
    before = _names(tmp_path)
    for limit in (0, 10**9):
        usage = prune_outputs(tmp_path, limit)
        assert usage.removed == [] and usage.bytes == _size(tmp_path) and usage.calls == 3
        assert not usage.over_limit
    assert _names(tmp_path) == before


def test_the_oldest_calls_lose_their_footage_first_and_their_pictures_only_when_that_is_not_enough(tmp_path: Path) -> None:
    for call in (1, 2, 3, 4):
        _call(tmp_path, call)
    (tmp_path / "events.jsonl").write_text('{"id": 1}\n' * 100)
    (tmp_path / "notes.txt").write_text("the club's own file")
    total = _size(tmp_path)
    per_footage = 2 * (40 * KB + KB + 2)

    # room for all but ~1.5 calls' footage: calls 1 and 2 lose theirs, their pictures stay
    usage = prune_outputs(tmp_path, total - int(1.5 * per_footage))
    assert usage.pruned_calls == [1, 2]
    left = _names(tmp_path)
    for call in (1, 2):
        assert not any(n.startswith(f"{call:06d}_") and n.endswith((".ts", ".idx", ".calibration.json")) for n in left)
        assert {f"{call:06d}_report.png", f"{call:06d}_replay.mp4"} <= left
    assert all(f"000003_{c}.ts" in left and f"000004_{c}.ts" in left for c in "ab")
    assert usage.bytes == _size(tmp_path) <= usage.max_bytes and usage.freed_bytes == total - usage.bytes

    # a limit below what footage frees: the oldest calls' pictures go too, never the newest call,
    # events.jsonl or a file that is no call's
    usage = prune_outputs(tmp_path, 1)
    assert usage.pruned_calls == [1, 2, 3] and usage.over_limit
    left = _names(tmp_path)
    assert {n for n in left if n.startswith("00000")} == {n for n in left if n.startswith("000004_")}
    assert {"events.jsonl", "notes.txt", "000004_a.ts", "000004_report.png"} <= left
    assert usage.calls == 1


def test_a_call_whose_replay_clip_is_still_to_render_is_left_whole(tmp_path: Path) -> None:
    for call in (1, 2, 3):
        _call(tmp_path, call)
    (tmp_path / "000001_replay.job.json").write_text("{}")  # replay_worker: the clip waits to be rendered
    usage = prune_outputs(tmp_path, 1)
    assert usage.pruned_calls == [2]
    left = _names(tmp_path)
    assert {"000001_a.ts", "000001_report.png", "000001_replay.job.json"} <= left
    assert not any(n.startswith("000002_") for n in left)


def test_a_missing_directory_is_empty_and_a_file_that_cannot_be_deleted_is_left(tmp_path: Path, monkeypatch) -> None:
    assert prune_outputs(tmp_path / "none", 1).bytes == 0
    for call in (1, 2):
        _call(tmp_path, call)
    real_unlink = Path.unlink

    def unlink(self: Path, missing_ok: bool = False) -> None:
        if self.name == "000001_a.ts":
            raise PermissionError(13, "Permission denied")
        real_unlink(self, missing_ok)

    monkeypatch.setattr(Path, "unlink", unlink)
    usage = prune_outputs(tmp_path, 1)
    assert "000001_a.ts" in _names(tmp_path) and str(tmp_path / "000001_a.ts") not in usage.removed
    assert usage.bytes == _size(tmp_path)


@settings(max_examples=40, deadline=None)
@given(sizes=st.lists(st.integers(1, 50), min_size=1, max_size=8), limit_kb=st.integers(1, 400))
def test_whatever_the_calls_the_pass_ends_under_the_limit_or_with_only_the_newest_call_left(sizes, limit_kb, tmp_path_factory) -> None:
    d = tmp_path_factory.mktemp("out")
    for call, kb in enumerate(sizes, 1):
        _call(d, call, footage_kb=kb, cams="a")
    usage = prune_outputs(d, limit_kb * KB)
    assert usage.bytes == _size(d)
    newest = len(sizes)
    assert all(f"{newest:06d}_{s}" in _names(d) for s in ("a.ts", "report.png", "replay.mp4"))
    if usage.over_limit:
        assert {n[:6] for n in _names(d)} == {f"{newest:06d}"}
    # oldest first: a call loses its footage only once every older call has lost its own
    footage_left = sorted(int(n[:6]) for n in _names(d) if n.endswith(".ts"))
    assert footage_left == list(range(footage_left[0], newest + 1))


@pytest.mark.parametrize("bad", [-1])
def test_the_limit_is_a_config_key_that_names_itself(bad: int) -> None:
    from appliance.config import ConfigError, parse_config

    with pytest.raises(ConfigError) as info:
        parse_config({"cameras": [{"name": "a", "driver": "mock"}], "outputs": {"max_mb": bad}})
    assert "outputs.max_mb" in str(info.value) + " ".join(info.value.problems)


class _Disk:
    """os.statvfs/os.stat for disk_plan: every path on one disk of `size_gb`, or `outputs` on another."""

    def __init__(self, monkeypatch, size_gb: float, outputs: Path | None = None, outputs_gb: float = 0.0) -> None:
        import os as _os

        real_stat = _os.stat

        class _Vfs:
            def __init__(self, size: float) -> None:
                self.f_frsize, self.f_blocks = 4096, int(size * 1e9 / 4096)

        def on_outputs(p) -> bool:
            return outputs is not None and Path(p).is_relative_to(outputs)

        def stat(p, *a, **kw):
            st = real_stat(p, *a, **kw)
            if on_outputs(p):
                return _os.stat_result((st.st_mode, st.st_ino, st.st_dev + 1) + tuple(st)[3:])
            return st

        import appliance.outputs.retention as retention

        monkeypatch.setattr(retention.os, "statvfs", lambda p: _Vfs(outputs_gb if on_outputs(p) else size_gb))
        monkeypatch.setattr(retention.os, "stat", stat)


def test_the_disk_plan_warns_when_the_ring_and_the_calls_do_not_fit_on_their_disk(tmp_path: Path, monkeypatch) -> None:
    from appliance.outputs.retention import disk_plan

    gib = 1024**3
    rec, out = tmp_path / "rec" / "not-made-yet", tmp_path / "events"
    _Disk(monkeypatch, 500.0)
    assert disk_plan(str(rec), 200 * gib, 1024, str(out), 51200) == []
    _Disk(monkeypatch, 256.0)  # a 256 GB disk: 200 GiB + 50 GiB + 1 GiB are 269.5 GB
    (w,) = disk_plan(str(rec), 200 * gib, 1024, str(out), 51200)
    assert "holds 256.0 GB, less than recording.max_bytes 214.7 GB + recording.min_free_mb 1.1 GB + " \
           "outputs.max_mb 53.7 GB = 269.5 GB" in w and "lower recording.max_bytes or outputs.max_mb" in w
    assert disk_plan(str(rec), 200 * gib, 1024, str(out), 0) == []  # no limit on the calls: nothing to add up
    out.mkdir()
    _Disk(monkeypatch, 256.0, outputs=out, outputs_gb=32.0)  # the calls on a disk of their own
    (w,) = disk_plan(str(rec), 200 * gib, 1024, str(out), 51200)
    assert w.startswith(f"the disk of {out} holds 32.0 GB, less than outputs.max_mb 53.7 GB") and "lower outputs.max_mb" in w


def test_config_check_prints_the_disk_plan_as_warnings_and_still_passes(tmp_path: Path, monkeypatch, capsys) -> None:
    from appliance.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[[cameras]]\nname = "a"\ndriver = "mock"\n[recording]\ndir = "{tmp_path}/rec"\n'
                   f'[outputs]\ndir = "{tmp_path}/out"\n')
    _Disk(monkeypatch, 100.0)
    assert main(["config", "check", str(cfg)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("OK — a (mock)") and out[1].startswith("warning: the disk of ") and len(out) == 2
