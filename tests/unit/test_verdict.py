import pytest

from appliance.analysis.verdict import IN, OUT, TOO_CLOSE, decide, decision_boundary_mm, true_call
from appliance.errors import UsageError


def test_touching_the_line_is_in_for_tennis():
    # mark radius 12: a contact 11 mm beyond the outer edge still touches the line
    assert decide(11.0, (10.0, 11.5), 50.0, 12.0, "in").call == IN
    assert decide(13.0, (12.5, 14.0), 50.0, 12.0, "in").call == OUT
    assert decide(12.0, (9.0, 15.0), 50.0, 12.0, "in").call == TOO_CLOSE
    assert true_call(11.9, 50.0, 12.0, "in") == IN and true_call(12.1, 50.0, 12.0, "in") == OUT


def test_touching_the_line_is_out_when_the_sport_says_so():
    assert decision_boundary_mm(50.0, 12.0, "out") == -62.0
    assert decide(-63.0, (-64.0, -62.5), 50.0, 12.0, "out").call == IN
    assert decide(-30.0, (-35.0, -25.0), 50.0, 12.0, "out").call == OUT  # on the line
    assert decide(-62.0, (-66.0, -58.0), 50.0, 12.0, "out").call == TOO_CLOSE
    assert true_call(-61.0, 50.0, 12.0, "out") == OUT


def test_margin_and_bad_rule():
    v = decide(20.0, (18.0, 22.0), 50.0, 12.0, "in")
    assert v.margin_mm == pytest.approx(8.0)
    with pytest.raises(UsageError):
        decide(0.0, (-1.0, 1.0), 50.0, 12.0, "maybe")
