"""ddc watch's frame (ddc.watch.render and its parts): pure functions on hand-built
statuses and samples, no Zenoh."""
import pytest
from ddc.watch import (BARS, T5_END, T5_SPAN, WIDTH, column_of, columns, render, sparkline,
                       step_view, time_axis, transient_from_status, trend_scale, window)

DESC = {"name": "water-tank", "pv_units": "degF", "mv_units": "kW", "mv_min": 0.0,
        "mv_max": 2.0, "dt": 1.0}
#: A change at t 100 s: t2 90, t4 120, t5 150 s after it.
TR = {"t_start": 100.0, "t2": 90.0, "t4": 120.0, "t5": 150.0}


def samples(t_end=300, change=100.0):
    """One sample a second: PV ramps from 73 to 70 after the change, SP steps, and the
    MV is the bang-bang sequence (1.1, then 0 to t2, 2 to t4, then 0.9)."""
    out = []
    for t in range(t_end + 1):
        after = t - change
        pv = 73.0 if after < 0 else 73.0 - 3.0 * min(1.0, after / 150.0)
        mv = (1.1 if after < 0 else 0.0 if after < 90 else 2.0 if after < 120 else 0.9)
        out.append((float(t), pv, 73.0 if after < 0 else 70.0, mv))
    return out


def trend_rows(frame: str) -> dict:
    """The frame's trend rows by their label (PV, SP, MV, axis), the bar part only."""
    rows = {}
    for line in frame.splitlines():
        body = line[5:5 + WIDTH]
        head = line[:5].strip()
        if head in ("PV", "SP", "MV") and len(line) >= 5 + WIDTH:
            rows[head] = body
        elif line.startswith("     ") and set(body) <= set("·0245|"):
            rows["axis"] = body
    return rows


def test_the_marks_sit_at_the_columns_of_the_change_t2_t4_and_t5():
    lo, hi = 40.0, 320.0
    axis = time_axis(lo, hi, TR, width=WIDTH)
    w = (hi - lo) / WIDTH
    for mark, t in (("0", 100.0), ("2", 190.0), ("4", 220.0), ("5", 250.0)):
        assert axis[int((t - lo) // w)] == mark, (mark, axis)
    assert set(axis) == set("·0245") and axis.count("·") == WIDTH - 4
    # Outside the window a mark is not drawn; no transient, no marks.
    assert "0" not in time_axis(150.0, 400.0, TR) and "5" in time_axis(150.0, 400.0, TR)
    assert set(time_axis(lo, hi, None)) == {"·"}
    assert column_of(hi, lo, hi) == WIDTH - 1 and column_of(lo - 1, lo, hi) is None


def test_the_window_covers_the_whole_transient_and_runs_past_t5_while_it_is_on():
    scale = trend_scale(None, TR, 1.0)
    assert scale == T5_SPAN * 150.0                  # a whole transient and its settling
    lo, hi = window(130.0, scale, TR)                # 30 s into it: the axis runs on
    assert hi == 100.0 + T5_END * 150.0 and lo == hi - scale and lo < 100.0
    assert window(500.0, scale, TR) == (500.0 - scale, 500.0)    # long after: now
    # Before any plan: the model's lags and dead time, else 200 sample periods; never
    # a fixed number of samples.
    model = {"models": {"up": {"Kp": 1.0, "T": 100.0, "b": 0.5, "d": 0.1}}}
    assert trend_scale(model, None, 1.0) == 2 * 100.0 * 1.6
    assert trend_scale(None, None, 0.5) == 100.0


def test_a_step_test_is_shown_whole_from_the_step_to_its_expected_end():
    ctl = {"t": 500.0, "mode": "STEP_TEST", "identification": {
        "phase": "step", "elapsed": 400.0, "expected": 1000.0, "accept_in": 600.0,
        "accept_at_least": 0.0}}
    view = step_view(ctl)
    assert view == {"t_start": 100.0, "t_end": 1000.0}
    lo, hi = window(500.0, trend_scale(ctl, view, 1.0), view)
    assert (lo, hi) == (100.0 + T5_END * 1000.0 - T5_SPAN * 1000.0, 100.0 + T5_END * 1000.0)
    axis = time_axis(lo, hi, view)
    assert axis.index("0") == column_of(100.0, lo, hi)
    assert axis.index("|") == column_of(1100.0, lo, hi)
    frame = render("L", DESC, ctl, None, [(t, 1.0, 1.0, 0.5) for t in range(0, 501)])
    assert trend_rows(frame)["axis"] == axis
    assert step_view({**ctl, "identification": {**ctl["identification"], "expected": None}}) \
        is None


def test_columns_hold_the_last_sample_and_leave_the_future_blank():
    trend = [(0.0, 1.0), (1.0, 2.0), (2.5, 3.0)]
    cols = columns(trend, 0.0, 4.0, width=4)             # columns of 1 s each
    assert cols == [(0.0, 1.0), (1.0, 2.0), (2.5, 3.0), None]
    assert columns(trend, -2.0, 2.0, width=4)[:2] == [None, None]
    assert columns([], 0.0, 1.0, 3) == [None] * 3


def test_pv_sp_and_mv_are_aligned_on_one_axis_with_the_marks():
    trend = samples()
    scale = trend_scale(None, TR, 1.0)
    frame = render("loop1", DESC, None, None, trend, transient=TR)
    rows = trend_rows(frame)
    assert set(rows) == {"PV", "SP", "MV", "axis"}, frame
    lo, hi = window(300.0, scale, TR)
    col = {m: rows["axis"].index(m) for m in "0245"}
    assert col["0"] == column_of(100.0, lo, hi) and col["5"] == column_of(250.0, lo, hi)
    mv, sp, pv = rows["MV"], rows["SP"], rows["PV"]
    # The MV on the plant's range 0..2 kW: lowest bar on the first bang, highest on
    # the second, and it changes at the t2 and t4 marks' columns.
    assert mv[col["0"] + 1] == BARS[0] and mv[col["2"] + 1] == BARS[-1]
    assert mv[col["2"] - 1] == BARS[0] and mv[col["4"] + 1] == BARS[int(0.9 / 2 * 8)]
    # PV and SP share a scale: SP is at the top before the change and at the bottom
    # after it, where the PV ends too.
    assert sp[col["0"] - 1] == BARS[-1] and sp[col["0"] + 1] == BARS[0]
    assert pv[0] == BARS[-1] and pv[-1] == BARS[0]
    assert "0 .. 2 kW" in frame and "70 .. 73 degF" in frame


def test_a_transient_is_told_from_the_status_alone():
    plan = {"t2": 90.0, "t4": 120.0, "t5": 150.0, "first_bound": 0.0, "second_bound": 2.0,
            "mf": 0.9, "r0": 73.0, "r": 70.0}
    for mode, t, left in (("BANG1", 130.0, 60.0), ("BANG2", 200.0, 20.0), ("HOLD", 230.0, 20.0)):
        st = {"mode": mode, "t": t, "time_left": left, "plan": plan}
        assert transient_from_status(st) == TR, mode
    assert transient_from_status({"mode": "REGULATING", "t": 1.0, "plan": plan}) is None


def test_identification_progress_and_the_plants_speed_are_shown():
    ctl = {"t": 64.0, "mode": "STEP_TEST", "condition": "OK", "pv": 1.0, "sp": 1.0, "mv": 0.5,
           "identification": {"phase": "step", "elapsed": 41.0, "expected": 120.0,
                              "accept_in": 80.0, "accept_at_least": 159.0, "speed": 30.0}}
    frame = render("L", DESC, ctl, {"mode": "realtime", "condition": "running", "speed": 30.0},
                   [])
    assert ("identifying: step test, 41 of ~120 s plant time; set points accepted in ~80 s "
            "plant time, ~2.7 s wall at 30x") in frame, frame
    assert "realtime running at 30x" in frame


def test_sparkline_scale():
    assert sparkline([0.0, 1.0, None, 0.5], lo=0.0, hi=1.0) == BARS[0] + BARS[-1] + " " + BARS[4]
    assert sparkline([None, None]) == "  "


def test_a_pv_at_rest_draws_flat_not_its_rounding_blown_up():
    from ddc.watch import _pv_scale, sparkline
    at_rest = [71.0 + 1e-9 * (-1) ** i for i in range(20)]
    lo, hi = _pv_scale(at_rest)
    assert hi - lo >= 71e-3 and len(set(sparkline(at_rest, 20, lo, hi))) == 1
    moving = [70.0 + 0.1 * i for i in range(20)]      # a real change keeps its own range
    assert _pv_scale(moving) == (min(moving), max(moving))


def test_the_marks_follow_the_plan_in_force_not_the_set_point_plan():
    """An adaptation at t2 moves the switches: the status's ``switches`` say where they
    are now, and the marks go there (the set-point plan still says the old ones)."""
    plan = {"t2": 74.2, "t4": 100.0, "t5": 124.0, "first_bound": 0.0, "second_bound": 2.0,
            "mf": 0.9, "r0": 73.3, "r": 71.0}
    st = {"mode": "BANG1", "t": 1367.0, "time_left": 20.8, "plan": plan,
          "switches": {"t_start": 1285.0, "t2": 1387.8, "t4": 1410.0, "t5": 1431.0}}
    assert transient_from_status(st) == {"t_start": 1285.0, "t2": pytest.approx(102.8),
                                         "t4": pytest.approx(125.0),
                                         "t5": pytest.approx(146.0)}


def test_a_pv_resting_at_zero_draws_flat_too():
    from ddc.watch import MIN_ABS_SPAN, _pv_scale
    lo, hi = _pv_scale([1e-12, -1e-12])
    assert hi - lo >= MIN_ABS_SPAN
