"""Metrics on hand-built command / ground-truth sequences (exact numbers)."""

from __future__ import annotations

import numpy as np
import pytest

from host import datasets as ds
from host.metrics import (
    CLOSE,
    OPEN,
    accuracy,
    confusion,
    correct_events,
    duration_s,
    events,
    intent_to_label,
    pooled,
    spurious_changes,
    spurious_changes_per_minute,
    summary,
    sustained_spurious,
)

RATE = 50.0  # frames per second, like the device's 50 Hz frames
DT = 1.0 / RATE


def seq(*runs: tuple[int, int]) -> np.ndarray:
    """Build a label sequence from (label, n_frames) runs."""
    return np.concatenate([np.full(n, v, dtype=np.int8) for v, n in runs])


def times(n: int, rate: float = RATE) -> np.ndarray:
    return np.arange(n, dtype=np.float64) / rate


# gt: 100 close, 100 open, 100 close (events at frames 100 and 200)
GT = seq((CLOSE, 100), (OPEN, 100), (CLOSE, 100))
T = times(GT.size)


def test_intent_to_label_table_i() -> None:
    intent = np.array([ds.RELAX, ds.OPEN, ds.CLOSE, ds.OPEN, ds.RELAX])
    assert intent_to_label(intent).tolist() == [CLOSE, OPEN, CLOSE, OPEN, CLOSE]
    with pytest.raises(ValueError, match="unknown intent"):
        intent_to_label(np.array([0, 3]))


def test_events_lists_gt_changes() -> None:
    evs = events(GT, T)
    assert [(e.index, e.label, e.prev_label) for e in evs] == [
        (100, OPEN, CLOSE),
        (200, CLOSE, OPEN),
    ]
    assert evs[0].t_s == pytest.approx(2.0)
    assert evs[1].t_s == pytest.approx(4.0)
    # relax <-> close is no event in the binary command space
    intent = np.array([ds.RELAX, ds.RELAX, ds.CLOSE, ds.CLOSE, ds.RELAX, ds.OPEN])
    assert [e.index for e in events(intent_to_label(intent), times(6))] == [5]


def test_perfect() -> None:
    cmd = GT.copy()
    rep = correct_events(cmd, GT, T)
    assert (rep.n_events, rep.n_correct) == (2, 2)
    assert rep.latencies_s == [0.0, 0.0]
    assert [r.reason for r in rep.results] == ["ok", "ok"]
    assert accuracy(cmd, GT) == 1.0
    assert spurious_changes(cmd, GT, T).tolist() == []
    assert confusion(cmd, GT).tolist() == [[200, 0], [0, 100]]


def test_lag_within_window_is_correct() -> None:
    # command follows 20 frames (0.4 s) late at both events
    cmd = seq((CLOSE, 120), (OPEN, 100), (CLOSE, 80))
    rep = correct_events(cmd, GT, T)
    assert rep.n_correct == 2
    assert rep.latencies_s == pytest.approx([0.4, 0.4])
    assert accuracy(cmd, GT) == pytest.approx(260 / 300)
    assert confusion(cmd, GT).tolist() == [[180, 20], [20, 80]]
    assert spurious_changes(cmd, GT, T).size == 0


def test_late_by_900ms_is_not_correct() -> None:
    # 45 frames at 50 Hz = 0.9 s after each gt change
    cmd = seq((CLOSE, 145), (OPEN, 100), (CLOSE, 55))
    rep = correct_events(cmd, GT, T)
    assert (rep.n_events, rep.n_correct) == (2, 0)
    assert [r.latency_s for r in rep.results] == [None, None]
    assert [r.reason for r in rep.results] == ["late", "late"]
    # both late changes are spurious: neither is a switch within the window
    assert spurious_changes(cmd, GT, T).tolist() == [145, 245]


def test_window_boundary_is_inclusive() -> None:
    # at 100 Hz, 0.85 s is exactly 85 frames
    gt = seq((CLOSE, 100), (OPEN, 200))
    t = times(gt.size, 100.0)
    on_edge = seq((CLOSE, 185), (OPEN, 115))
    past_edge = seq((CLOSE, 186), (OPEN, 114))
    r1 = correct_events(on_edge, gt, t)
    r2 = correct_events(past_edge, gt, t)
    assert r1.n_correct == 1
    assert r1.results[0].latency_s == pytest.approx(0.85)
    assert r2.n_correct == 0
    assert r2.results[0].reason == "late"
    # a custom window
    assert correct_events(past_edge, gt, t, window_s=0.86).n_correct == 1


def test_already_equal_at_the_change_is_correct_at_0_ms() -> None:
    # DESIGN: "A command already equal at the change is correct at 0 ms." The command
    # goes OPEN 10 frames before the gt change and stays: correct, latency 0; its change
    # came before any label change, so it is no event's switch: spurious
    cmd = seq((CLOSE, 90), (OPEN, 110), (CLOSE, 100))
    rep = correct_events(cmd, GT, T)
    first, second = rep.results
    assert (first.correct, first.latency_s, first.reason) == (True, 0.0, "ok")
    assert (first.settle_index, first.switch_index) == (100, None)
    assert (second.correct, second.latency_s, second.switch_index) == (True, 0.0, 200)
    assert rep.n_correct == 2
    assert spurious_changes(cmd, GT, T).tolist() == [90]
    assert accuracy(cmd, GT) == pytest.approx(290 / 300)


def test_anticipation_then_dip_then_return_within_window_is_correct() -> None:
    # OPEN early at 95, back to CLOSE at 102, OPEN again at 110 (0.2 s after the gt change)
    cmd = seq((CLOSE, 95), (OPEN, 7), (CLOSE, 8), (OPEN, 90), (CLOSE, 100))
    rep = correct_events(cmd, GT, T)
    assert rep.results[0].correct is True
    assert rep.results[0].latency_s == pytest.approx(0.2)
    assert rep.results[0].settle_index == rep.results[0].switch_index == 110
    assert spurious_changes(cmd, GT, T).tolist() == [95, 102]


def test_stuck_command_misses_the_open_and_is_right_about_the_close() -> None:
    cmd = np.full(GT.size, CLOSE, dtype=np.int8)
    rep = correct_events(cmd, GT, T)
    assert [r.reason for r in rep.results] == ["missed", "ok"]
    assert rep.latencies_s == [0.0]  # the close: already equal at the change
    assert rep.n_correct == 1
    assert accuracy(cmd, GT) == pytest.approx(200 / 300)


def test_flicker_after_reaching_label() -> None:
    # reaches OPEN at 110 (0.2 s), flickers to CLOSE at 150..151, back OPEN at 152
    cmd = seq((CLOSE, 110), (OPEN, 40), (CLOSE, 2), (OPEN, 48), (CLOSE, 100))
    rep = correct_events(cmd, GT, T)
    first, second = rep.results
    # it stays OPEN only from 152 (1.04 s): the label was reached in the window but
    # not held; a failed event has no latency
    assert (first.correct, first.reason, first.latency_s) == (False, "left_label", None)
    assert first.switch_index == 110
    assert second.correct is True
    assert rep.n_correct == 1
    assert spurious_changes(cmd, GT, T).tolist() == [150, 152]


def test_flicker_inside_the_window_settles_at_the_return() -> None:
    # reaches at 105, leaves at 108, comes back at 112 (0.24 s) and stays: equal to the
    # label at a frame inside the window and from there to the next change: correct at
    # 0.24 s. Only the first switch (105) is the event's; 108 and 112 are spurious
    cmd = seq((CLOSE, 105), (OPEN, 3), (CLOSE, 4), (OPEN, 88), (CLOSE, 100))
    rep = correct_events(cmd, GT, T)
    r = rep.results[0]
    assert (r.correct, r.reason, r.settle_index, r.switch_index) == (True, "ok", 112, 105)
    assert r.latency_s == pytest.approx(0.24)
    assert spurious_changes(cmd, GT, T).tolist() == [108, 112]


def test_no_events() -> None:
    n = 3000  # 60 s at 50 Hz
    gt = np.full(n, CLOSE, dtype=np.int8)
    t = times(n)
    quiet = gt.copy()
    rep = correct_events(quiet, gt, t)
    assert (rep.n_events, rep.n_correct) == (0, 0)
    assert spurious_changes_per_minute(quiet, gt, t) == 0.0
    blip = quiet.copy()
    blip[1000:1010] = OPEN
    assert spurious_changes(blip, gt, t).tolist() == [1000, 1010]
    assert duration_s(t) == pytest.approx(60.0)
    assert spurious_changes_per_minute(blip, gt, t) == pytest.approx(2.0)
    s = summary(blip, gt, t)
    assert s["n_events"] == 0
    assert s["correct_share"] is None
    assert s["median_latency_s"] is None


def test_command_changes_before_first_gt_change() -> None:
    cmd = seq((CLOSE, 20), (OPEN, 10), (CLOSE, 75), (OPEN, 95), (CLOSE, 100))
    rep = correct_events(cmd, GT, T)
    assert rep.n_correct == 2
    assert rep.latencies_s == pytest.approx([0.1, 0.0])
    assert spurious_changes(cmd, GT, T).tolist() == [20, 30]
    # 300 frames = 6 s = 0.1 min -> 2 spurious changes = 20 per minute
    assert spurious_changes_per_minute(cmd, GT, T) == pytest.approx(20.0)


def test_command_change_after_next_event_does_not_count() -> None:
    # gt OPEN for only 0.4 s (frames 100..119); command goes OPEN at 125, after the gt
    # has already gone back to CLOSE: event 1 missed, event 2 already at label
    gt = seq((CLOSE, 100), (OPEN, 20), (CLOSE, 180))
    cmd = seq((CLOSE, 125), (OPEN, 175))
    rep = correct_events(cmd, gt, times(gt.size))
    # the close event: CLOSE at its change but not held (OPEN from 125 to the end)
    assert [r.reason for r in rep.results] == ["missed", "left_label"]
    assert spurious_changes(cmd, gt, times(gt.size)).tolist() == [125]


def test_last_event_at_end_of_record() -> None:
    gt = seq((CLOSE, 100), (OPEN, 5))
    t = times(gt.size)
    cmd = seq((CLOSE, 102), (OPEN, 3))
    rep = correct_events(cmd, gt, t)
    (r,) = rep.results
    assert (r.correct, r.window_truncated) == (True, True)
    assert r.latency_s == pytest.approx(0.04)
    # gt changes on the very last frame and the command never follows
    gt2 = seq((CLOSE, 100), (OPEN, 1))
    cmd2 = np.full(101, CLOSE, dtype=np.int8)
    (r2,) = correct_events(cmd2, gt2, times(101)).results
    assert (r2.correct, r2.reason, r2.window_truncated, r2.latency_s) == (
        False,
        "missed",
        True,
        None,
    )
    # ...and if the command changes on that same last frame it is correct, latency 0
    (r3,) = correct_events(gt2.copy(), gt2, times(101)).results
    assert (r3.correct, r3.latency_s) == (True, 0.0)


def test_not_truncated_in_the_middle() -> None:
    rep = correct_events(GT.copy(), GT, T)
    assert [r.window_truncated for r in rep.results] == [False, False]


def test_confusion_rows_gt_cols_cmd() -> None:
    gt = np.array([CLOSE, CLOSE, CLOSE, OPEN, OPEN])
    cmd = np.array([CLOSE, OPEN, OPEN, OPEN, CLOSE])
    assert confusion(cmd, gt).tolist() == [[1, 2], [1, 1]]
    assert accuracy(cmd, gt) == pytest.approx(0.4)


def test_summary_numbers() -> None:
    cmd = seq((CLOSE, 120), (OPEN, 100), (CLOSE, 80))
    s = summary(cmd, GT, T)
    assert s["n_frames"] == 300
    assert s["duration_s"] == pytest.approx(6.0)
    assert s["accuracy"] == pytest.approx(260 / 300)
    assert (s["n_events"], s["n_correct"], s["correct_share"]) == (2, 2, 1.0)
    assert s["median_latency_s"] == pytest.approx(0.4)
    assert s["event_reasons"] == ["ok", "ok"]
    assert s["n_spurious_changes"] == 0
    assert s["spurious_changes_per_min"] == 0.0
    assert s["confusion"] == [[180, 20], [20, 80]]


def test_input_validation() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        accuracy(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="CLOSE=0 / OPEN=1"):
        accuracy(np.array([0, 2]), np.array([0, 1]))
    with pytest.raises(ValueError, match="strictly increasing"):
        correct_events(np.zeros(3), np.zeros(3), np.array([0.0, 0.02, 0.02]))
    with pytest.raises(ValueError, match="empty"):
        accuracy(np.zeros(0), np.zeros(0))


def test_median_latency_is_over_correct_events_only() -> None:
    # event 1 correct at 0.2 s; event 2 (to CLOSE) comes 1.2 s late: failed, no latency.
    # Before this rule the CLI printed "0/2 correct, 680 ms" for such records.
    cmd = seq((CLOSE, 110), (OPEN, 150), (CLOSE, 40))
    s = summary(cmd, GT, T)
    assert (s["n_events"], s["n_correct"]) == (2, 1)
    assert s["latencies_s"] == pytest.approx([0.2])
    assert s["median_latency_s"] == pytest.approx(0.2)
    assert s["event_reasons"] == ["ok", "late"]
    never = summary(seq((CLOSE, 150), (OPEN, 150)), GT, T)  # both events fail
    assert never["n_correct"] == 0 and never["median_latency_s"] is None


def test_only_the_first_switch_to_the_new_label_is_not_spurious() -> None:
    # to OPEN at 105, back to CLOSE at 120, OPEN again at 125 (all inside the window)
    # and a CLOSE blip during the sustained open at 170..171
    cmd = seq((CLOSE, 105), (OPEN, 15), (CLOSE, 5), (OPEN, 45), (CLOSE, 2), (OPEN, 28),
              (CLOSE, 100))
    assert spurious_changes(cmd, GT, T).tolist() == [120, 125, 170, 172]
    assert sustained_spurious(cmd, GT, T).tolist() == [170]  # the only one away from gt
    # 4 spurious changes in 6 s
    assert spurious_changes_per_minute(cmd, GT, T) == pytest.approx(40.0)


def test_a_switch_belongs_to_its_own_event_only() -> None:
    # gt OPEN for 0.3 s only; the command opens 0.4 s after the open, i.e. after the gt
    # has gone back to CLOSE (inside 850 ms of the first change, but in the next span)
    gt = seq((CLOSE, 100), (OPEN, 15), (CLOSE, 185))
    cmd = seq((CLOSE, 120), (OPEN, 30), (CLOSE, 150))
    rep = correct_events(cmd, gt, times(gt.size))
    assert [r.reason for r in rep.results] == ["missed", "ok"]
    assert rep.results[1].latency_s == pytest.approx((150 - 115) * DT)
    # the change to OPEN at 120 is in the CLOSE event's span: spurious; the return to
    # CLOSE at 150 is that event's switch (0.7 s)
    assert spurious_changes(cmd, gt, times(gt.size)).tolist() == [120]


def test_sustained_spurious_without_any_label_change() -> None:
    # a record of one label only (a whole rest file): changes away from it count once the
    # record is window_s old; this raised IndexError in host/evaluate.py before
    gt = np.zeros(200, dtype=np.int8)
    cmd = gt.copy()
    cmd[30:40] = OPEN  # 0.6 s after the start: not yet sustained
    cmd[100:110] = OPEN  # 2.0 s
    assert sustained_spurious(cmd, gt, times(200)).tolist() == [100]
    assert spurious_changes(cmd, gt, times(200)).tolist() == [30, 40, 100, 110]
    assert sustained_spurious(gt, gt, times(200)).tolist() == []


def test_pooled_adds_records_up() -> None:
    a = summary(seq((CLOSE, 120), (OPEN, 100), (CLOSE, 80)), GT, T)  # 2/2 at 0.4 s
    b = summary(seq((CLOSE, 110), (OPEN, 150), (CLOSE, 40)), GT, T)  # 1/2 at 0.2 s, 1 spur
    p = pooled([a, b])
    assert (p["records"], p["n_frames"], p["n_events"], p["n_correct"]) == (2, 600, 4, 3)
    assert p["duration_s"] == pytest.approx(12.0)
    assert p["latencies_s"] == pytest.approx([0.4, 0.4, 0.2])
    assert p["median_latency_s"] == pytest.approx(0.4)
    assert p["n_spurious_changes"] == 1
    assert p["spurious_changes_per_min"] == pytest.approx(5.0)
    assert p["accuracy"] == pytest.approx((260 + 230) / 600)  # b: 10 + 60 frames off
    assert p["confusion"] == (np.asarray(a["confusion"]) + np.asarray(b["confusion"])).tolist()
    with pytest.raises(ValueError, match="nothing to pool"):
        pooled([])
