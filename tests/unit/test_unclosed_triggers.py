"""What a start takes from events.jsonl: the next call number and the triggers left to measure."""

from __future__ import annotations

import collections

from appliance.daemon.supervisor import unclosed_triggers


def _trigger(i: int) -> dict:
    return {"kind": "trigger", "id": i, "t_trigger_ns": 10**12 * i, "source": "button"}


def test_a_trigger_stays_open_until_a_verdict_other_than_a_stops_not_measured_closes_it() -> None:
    lines = [
        _trigger(1), {"kind": "verdict", "id": 1, "verdict": "IN"},
        _trigger(2), {"kind": "verdict", "id": 2, "verdict": "NOT_MEASURED", "reason": "daemon_stopped"},
        {"kind": "recovery", "id": 2, "attempt": 1},
        _trigger(3),  # killed: no line at all
        {"kind": "line_check", "cameras": {}},  # no call's
        _trigger(4), {"kind": "verdict", "id": 4, "verdict": "NOT_MEASURED", "reason": "recorded_before_reboot"},
        {"kind": "recovery", "id": 1, "attempt": 1},  # of a closed call: not counted
        {"kind": "verdict", "id": 5, "verdict": "OUT"},  # its press could not be journalled: still numbered
        {"kind": "verdict", "id": 6, "verdict": "IN"}, _trigger(6),  # a line out of order: closed all the same
        {"kind": "replay", "id": True},  # not a number
    ]
    last_id, (journal, tries) = unclosed_triggers(iter(lines))
    assert last_id == 6
    assert sorted(journal) == [2, 3] and journal[3]["t_trigger_ns"] == 3 * 10**12
    assert tries == collections.Counter({2: 1})


def test_an_empty_or_missing_file_starts_at_one() -> None:
    assert unclosed_triggers(iter([])) == (0, ({}, collections.Counter()))
