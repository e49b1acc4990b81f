"""runtime.reporting: rejection counters and status pacing, driven by an injected clock."""
import pytest

from runtime.reporting import Rejections, StatusPacer

CATS = ("malformed", "invalid", "out_of_range")


def test_rejections_count_by_kind_and_rate_limit_the_log_line():
    r = Rejections(["pv_sample"], CATS, log_period=1.0)
    assert r.count("pv_sample", "invalid", "pv not finite", now=0.0).startswith(
        "rejected pv_sample message (invalid, 1 so far)")
    assert r.count("pv_sample", "invalid", "again", now=0.5) is None      # within 1 s
    assert r.count("pv_sample", "malformed", "x", now=0.6) is not None    # other category
    line = r.count("pv_sample", "invalid", "third", now=1.01)
    assert "3 so far" in line
    assert r.snapshot() == {"pv_sample": {"malformed": 1, "invalid": 3, "out_of_range": 0}}
    assert r.last == "pv_sample: third" and r.last_reason == "third"
    r.count("setpoint", "out_of_range", "r 1e9", now=2.0)               # a kind not listed
    assert r.by_category() == {"malformed": 1, "invalid": 3, "out_of_range": 1}


def test_status_pacer_periodic_and_early_with_a_minimum_gap():
    p = StatusPacer(period=1.0, min_gap=0.1)
    assert p.due(0.0)                       # nothing sent yet
    p.sent(0.0)
    assert not p.due(0.5)
    p.soon()
    assert not p.due(0.05) and p.due(0.1)   # early, but not within min_gap
    p.sent(0.1)
    assert not p.early and not p.due(1.0) and p.due(1.1)
    with pytest.raises(ValueError):
        StatusPacer(period=0)
