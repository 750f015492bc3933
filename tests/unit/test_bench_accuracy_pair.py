"""bench.accuracy_pair's report: the four ways side by side, and a run with nothing to pair."""

from __future__ import annotations


def test_the_report_sets_the_ways_side_by_side_on_the_shots_both_cameras_measured():
    from bench.accuracy_pair import Shot, report

    shots = [Shot(1, 0, 100.0, 0.0, {"a": (103.0, 95.0, 111.0), "b": (96.0, 88.0, 104.0),
                                     "average": (99.5, 94.0, 105.0), "joint": (100.5, 97.0, 104.0)}),
             Shot(1, 1, -80.0, 0.0, {"a": (-92.0, -99.0, -85.0), "b": (-78.0, -84.0, -72.0),
                                     "average": (-85.0, -90.0, -80.0), "joint": (-81.0, -85.0, -77.0)},
                  joint_refused="too few frames"),
             Shot(1, 2, 5.0, 0.0, {"a": (6.0, 1.0, 11.0)})]  # camera b lost it: not in the rows
    text = report(shots)
    assert text.splitlines()[0].startswith("3 shots near the line, 2 measured by both cameras")
    rows = {line.split()[0]: line.split() for line in text.splitlines()[2:6]}
    assert rows["a"][1:4] == ["2", "7.50", "7.50"]  # n, mean and median |error|
    assert rows["joint"][1:3] == ["2", "0.75"]
    assert rows["a"][8] == "50.0%"  # a's second interval misses the truth
    assert "gain of the joint fit over the average (mean |error|): +2.00 mm" in text
    assert "joint fit refused (the average called): too few frames 1" in text


def test_a_run_where_no_shot_was_measured_by_both_cameras_says_so_instead_of_failing():
    from bench.accuracy_pair import Shot, report

    text = report([Shot(1, 0, 100.0, 0.0, {"a": (103.0, 95.0, 111.0)}), Shot(1, 1, 10.0, 0.0, {})])
    assert "2 shots near the line, 0 measured by both cameras" in text
    assert "a: measured 1 of 2 shots, mean 3.00 mm, max 3.0 mm" in text
    assert "b: measured 0 of 2 shots" in text
    assert "no shot was measured by both cameras" in text
    assert report([]).splitlines()[-1].startswith("no shot was measured by both cameras")
