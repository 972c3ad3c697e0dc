"""core.safety at the exact edge of each rule, under CPython and MicroPython: every limit,
hold and window one count or one microsecond either side, each answer worked out from the
configuration's defaults (docs/safety.md). What control_cases shows in the large (a fault
trips, a fault clears) is pinned here at the boundary, where a comparison turned or a
constant off by one would otherwise pass.

The defaults, in the units safety works in (200 encoder counts per mm, 1000 load-cell
counts per N, as control_cases): soft 60000, hard 75000, force_min -15000, FORCE_HARD
clears below 30000; follow 1000 and a climb of 3000; slack 3000; home 100 counts and the
stroke's end 3900; stall_error and encoder_wrong 200 counts, stall_speed 100 counts/s at
stall_duty 400; loadcell_timeout 60000 us, stall 300000, release_confirm 200000, emg
timeout 100000 and settle 500000, fault_clear 500000, button_max 60000000; the coast
before an uncommanded retraction counts, 300000 us; the EMG rate window, 1000000 us.
"""
from core import faults
from core.config import DEFAULTS
from core.safety import RANGE_LIMIT, Safety

CPM = 200.0
CPN = 1000.0
P = 10000  # us: one control period at 100 Hz


def _safety(**kw):
    cfg = dict(DEFAULTS)
    cfg["loadcell_counts_per_n"] = CPN
    cfg.update(kw)
    return Safety(cfg, CPM)


class _Cell:
    """Conversions of exactly f counts above the tare, the raw value changing each time (a
    run of identical raw conversions is a stuck ADC): raw f + k with a tare of k."""

    def __init__(self):
        self.i = 0

    def sample(self, s, f):
        self.i += 1
        k = 7 * (self.i % 2)
        return s.loadcell_sample(f + k, k)


def _chk(s, cell, f, dt=P, duty=0, dx=0, error=0, x=1000, emg_age=None, emg_needed=False,
         button=False):
    """One period: a conversion of f counts (None: none), then the check. x defaults to
    5 mm out, away from home and the stroke's end."""
    if f is not None:
        cell.sample(s, f)
    return s.check(dt, duty, dx, error, x, emg_age, emg_needed, button)


def _on(s, code):
    return bool(s.active & code)


# the load cell's limits ---------------------------------------------------------------

def test_range_and_force_limits_at_their_exact_counts():
    s = _safety()
    assert s.force == 0  # nothing measured yet: telemetry reports no force
    assert s.loadcell_sample(RANGE_LIMIT - 1, RANGE_LIMIT - 1001) is True and not s.active
    assert s.force == 1000
    assert s.loadcell_sample(RANGE_LIMIT, RANGE_LIMIT - 1000) is False
    assert _on(s, faults.LOADCELL_RANGE)
    assert RANGE_LIMIT == 0x7FFFF0  # 15 counts inside the HX711's saturation, 0x7FFFFF
    # the negative end, with a tare that far down so force_min is not what refuses
    s = _safety()
    assert s.loadcell_sample(-RANGE_LIMIT + 1, -RANGE_LIMIT + 1) is True and not s.active
    for raw in (-RANGE_LIMIT, -RANGE_LIMIT - 1):
        s = _safety()
        assert s.loadcell_sample(raw, raw) is False and _on(s, faults.LOADCELL_RANGE), raw
    # force_min (-15 N): a reading at it is a reading, one count below is not
    s = _safety()
    assert s.loadcell_sample(-15000, 0) is True and not s.active
    assert s.loadcell_sample(-15001, 0) is False and _on(s, faults.LOADCELL_RANGE)
    # the hard limit (75 N): at it, not one count below
    s = _safety()
    s.loadcell_sample(74999, 0)
    assert not s.active
    s.loadcell_sample(75000, 0)
    assert _on(s, faults.FORCE_HARD)


# holds: a fault clears once its condition held fault_clear_ms --------------------------

def _hard(s, cell):
    cell.sample(s, 80000)
    _chk(s, cell, 80000)  # the period it tripped in: its condition does not hold
    assert _on(s, faults.FORCE_HARD)


def test_force_hard_clears_after_exactly_fault_clear_ms_below_half_the_soft_limit():
    s, c = _safety(), _Cell()
    _hard(s, c)
    for _ in range(49):
        _chk(s, c, 29999)
    _chk(s, c, 29999, dt=P - 1)  # held 499999 us
    assert _on(s, faults.FORCE_HARD)
    _chk(s, c, 29999, dt=1)  # 500000
    assert not s.active
    # at exactly half the soft limit the condition does not hold: never clears
    s, c = _safety(), _Cell()
    _hard(s, c)
    for _ in range(100):
        _chk(s, c, 30000)
    assert _on(s, faults.FORCE_HARD)
    # held time is a sum, not a count of periods: 17 of 30 ms pass 500 ms
    s, c = _safety(), _Cell()
    _hard(s, c)
    for _ in range(16):
        _chk(s, c, 20000, dt=30000)
    assert _on(s, faults.FORCE_HARD)
    _chk(s, c, 20000, dt=30000)
    assert not s.active
    # a period out of the condition starts the hold again from 0
    s, c = _safety(), _Cell()
    _hard(s, c)
    for _ in range(30):
        _chk(s, c, 20000)
    _chk(s, c, 40000)
    for _ in range(49):
        _chk(s, c, 20000)
    _chk(s, c, 20000, dt=P - 1)
    assert _on(s, faults.FORCE_HARD)
    _chk(s, c, 20000, dt=1)
    assert not s.active


def test_a_fault_raised_again_restarts_its_own_hold():
    # LOADCELL_RANGE (bit 2): a bad conversion and a good one in the same period re-raise
    # it while its condition (a usable reading) holds: the hold restarts at that period
    s, c = _safety(), _Cell()
    s.loadcell_sample(None, 0)
    _chk(s, c, None)
    for _ in range(30):
        _chk(s, c, 1000)
    assert _on(s, faults.LOADCELL_RANGE)  # 300 ms held
    s.loadcell_sample(None, 0)
    _chk(s, c, 1000)  # re-raised, then held 10 ms
    for _ in range(48):
        _chk(s, c, 1000)
    _chk(s, c, 1000, dt=P - 1)  # 499999 us since the second raise
    assert _on(s, faults.LOADCELL_RANGE)
    _chk(s, c, 1000, dt=1)
    assert not s.active


def test_an_exception_holds_one_period_before_its_clear_time_starts():
    # the period after the step raised, EXCEPTION's condition (no exception) has not held
    s, c = _safety(), _Cell()
    _chk(s, c, 1000)
    s.exception()
    assert s.safe()
    for _ in range(50):
        _chk(s, c, 1000)
    assert _on(s, faults.EXCEPTION)  # 1 period not held + 49 held: 490 ms
    _chk(s, c, 1000)
    assert not s.active
    # other faults raised meanwhile (one below it, one above) do not restart its hold
    s, c = _safety(), _Cell()
    _chk(s, c, 1000)
    s.exception()
    for _ in range(30):
        _chk(s, c, 1000)
    s.latch(faults.MODEL)
    c.sample(s, 80000)
    for _ in range(20):
        _chk(s, c, 1000)
    assert _on(s, faults.EXCEPTION)
    _chk(s, c, 1000)
    assert not _on(s, faults.EXCEPTION) and _on(s, faults.FORCE_HARD | faults.MODEL)


def test_loadcell_silent_one_us_past_the_timeout_and_clears_exactly_after_fault_clear():
    s, c = _safety(), _Cell()
    _chk(s, c, 1000)  # a conversion, read this period: its age is 0
    _chk(s, c, None, dt=59999)
    _chk(s, c, None, dt=1)  # 60 ms without one: at the timeout, not past it
    assert not s.active
    _chk(s, c, None, dt=1)
    assert _on(s, faults.LOADCELL_SILENT)
    for _ in range(8):  # a conversion every 60 ms: not silent, and it clears at 500 ms
        _chk(s, c, 1000, dt=60000)
    assert _on(s, faults.LOADCELL_SILENT)  # 480 ms
    _chk(s, c, 1000, dt=60000)
    assert not s.active


def test_a_conversion_read_after_a_late_period_is_not_silence():
    """The loop late by half a second (a flash erase, a collection charged by the cost
    model): the HX711 kept converting, and the period's read is a new conversion. Before
    the fix its age was the late period's length: LOADCELL_SILENT, the hand released."""
    s, c = _safety(), _Cell()
    _chk(s, c, 1000)
    _chk(s, c, 1000, dt=459000)
    assert not s.active
    assert s.cell_age == 0
    _chk(s, c, None, dt=60001)  # and silence is still silence
    assert _on(s, faults.LOADCELL_SILENT)


def test_emg_timeout_settles_after_exactly_emg_settle_ms_of_frames():
    s, c = _safety(), _Cell()
    _chk(s, c, 1000, emg_age=100001, emg_needed=True)
    assert _on(s, faults.EMG_TIMEOUT)
    for _ in range(49):
        _chk(s, c, 1000, emg_age=5000, emg_needed=True)
    _chk(s, c, 1000, dt=P - 1, emg_age=5000, emg_needed=True)  # 499999 us flowing
    assert _on(s, faults.EMG_TIMEOUT)
    _chk(s, c, 1000, dt=1, emg_age=5000, emg_needed=True)
    assert not _on(s, faults.EMG_TIMEOUT)
    # a sum of 30 ms periods passes 500 ms at the 17th
    s, c = _safety(), _Cell()
    _chk(s, c, 1000, emg_age=None, emg_needed=True)
    for _ in range(16):
        _chk(s, c, 1000, dt=30000, emg_age=5000, emg_needed=True)
    assert _on(s, faults.EMG_TIMEOUT)
    _chk(s, c, 1000, dt=30000, emg_age=5000, emg_needed=True)
    assert not _on(s, faults.EMG_TIMEOUT)


def test_emg_timeout_settling_clears_it_alone_and_the_faults_after_it_still_clear():
    # EMG_TIMEOUT's bit is 4: the latched ENCODER stays when it settles, and EXCEPTION
    # (bit 5) clears on its own hold while EMG_TIMEOUT is still active
    s, c = _safety(), _Cell()
    _chk(s, c, 1000)
    s.latch(faults.ENCODER)
    s.exception()
    for _ in range(51):
        _chk(s, c, 1000, emg_age=None, emg_needed=True)
    assert s.active == faults.ENCODER | faults.EMG_TIMEOUT
    for _ in range(50):
        _chk(s, c, 1000, emg_age=5000, emg_needed=True)
    assert s.active == faults.ENCODER


def test_button_stuck_one_microsecond_past_button_max():
    s = _safety()
    s.check(60000000, 0, 0, 0, 1000, None, False, True)  # held exactly 60 s
    assert not _on(s, faults.BUTTON_STUCK)
    s.check(1, 0, 0, 0, 1000, None, False, True)
    assert _on(s, faults.BUTTON_STUCK)


# the encoder's rules ----------------------------------------------------------------

def test_a_taut_tendon_at_home_after_exactly_release_confirm_ms():
    # at x = 100 counts (0.5 mm: home, inclusive), 1 count above slack
    s, c = _safety(), _Cell()
    for _ in range(19):
        _chk(s, c, 3001, x=100)
    _chk(s, c, 3001, x=100, dt=P - 1)  # 199999 us
    assert not s.active
    _chk(s, c, 3001, x=100, dt=1)
    assert _on(s, faults.ENCODER)
    # a slack period starts the wait again from 0
    s, c = _safety(), _Cell()
    for _ in range(5):
        _chk(s, c, 5000, x=0)
    _chk(s, c, 2000, x=0)
    for _ in range(19):
        _chk(s, c, 5000, x=0)
    _chk(s, c, 5000, x=0, dt=P - 1)
    assert not s.active
    _chk(s, c, 5000, x=0, dt=1)
    assert _on(s, faults.ENCODER)
    # 15 ms periods pass 200 ms at the 14th
    s, c = _safety(), _Cell()
    for _ in range(13):
        _chk(s, c, 5000, x=0, dt=15000)
    assert not s.active
    _chk(s, c, 5000, x=0, dt=15000)
    assert _on(s, faults.ENCODER)


def test_a_tendon_still_letting_go_at_home_is_not_an_encoder_fault():
    """The soak's false ENCODER: late periods slow the release's last millimetre, and the
    tendon is above slack at the home count past release_confirm_ms while its force falls
    (measured: 7.7 N to 3.7 N in 370 ms, duty -164 to -41). A wait that shed RELAX_N (1 N,
    1000 counts) starts another; one that shed a count less is the count lying."""
    s, c = _safety(), _Cell()
    f = 8000
    for _ in range(4):  # 60 counts less a period: 1.14 N by each verdict, another wait
        for _ in range(20):
            _chk(s, c, f, x=0, duty=-50)
            f -= 60
        assert not s.active, f
    for drop, fault in ((1000, False), (999, True)):
        s, c = _safety(), _Cell()
        _chk(s, c, 8000, x=0)  # the wait begins at 8 N
        for _ in range(18):
            _chk(s, c, 8000, x=0)
        _chk(s, c, 8000 - drop, x=0)  # 200 ms: the verdict
        assert _on(s, faults.ENCODER) == fault, drop
    # and when it stops falling above slack, the next wait ends in the fault
    s, c = _safety(), _Cell()
    for k in range(39):
        _chk(s, c, 9000 - 60 * min(k, 19), x=0)  # 1.14 N in the first wait, then steady
    assert not s.active
    _chk(s, c, 9000 - 60 * 19, x=0)
    assert _on(s, faults.ENCODER)


def _first_encoder(force, n):
    """The period at which ENCODER comes, one conversion a period at the home count."""
    s, c = _safety(), _Cell()
    for i in range(n):
        _chk(s, c, int(force(i)), x=0)
        if s.active & faults.ENCODER:
            return i
    return None


def test_a_swinging_force_at_home_cannot_defer_encoder():
    """REVIEW s17 F1: with each wait judged against its own start, a 5 Hz clonus (5 N about
    20 N) or a force that climbs back between waits deferred ENCODER for ever. Against the
    first wait's force, 1 N down per wait: a force that does not fall on average gets a
    few waits at most (20 periods each), a monotone fall from 20 N 17 at most."""
    import math

    for period, amp in ((20, 5000), (10, 4000)):  # clonus 5 Hz, tremor 10 Hz
        for phase in range(0, 2 * period, 3):
            got = _first_encoder(lambda i, a=amp, ph=phase, n=period: 20000 + a * math.sin(
                2 * math.pi * (i + ph / 2) / n), 3000)
            assert got is not None and got <= 8 * 20, (period, phase, got)
    got = _first_encoder(lambda i: 20000 - 55 * (i % 20), 3000)  # teeth: no trend
    assert got is not None and got <= 3 * 20, got
    got = _first_encoder(lambda i: max(20000 - 60 * i, 3500), 6000)  # falls, then holds
    assert got is not None and got <= 18 * 20 + 20, got


def test_taut_means_above_slack_at_or_below_the_home_count():
    for f, x in ((3000, 0),  # exactly slack: slack
                 (2000, 0),  # 2 N: slack
                 (5000, 101),  # 0.505 mm: not home
                 (5000, 150)):
        s, c = _safety(), _Cell()
        for _ in range(40):
            _chk(s, c, f, x=x)
        assert not s.active, (f, x, faults.names(s.active))


def test_uncommanded_retraction_counts_after_exactly_the_coast_and_beyond_encoder_wrong():
    # slack (1 N) and 5 mm out, so only this rule can speak
    for retract_first in (False, True):
        s, c = _safety(), _Cell()
        if retract_first:
            _chk(s, c, 1000, duty=500)  # a retraction: the idle time starts again after it
        for _ in range(29):
            _chk(s, c, 1000)
        _chk(s, c, 1000, dt=P - 1, dx=150)  # idle 299999 us: still coasting, not counted
        _chk(s, c, 1000, dt=1, dx=50)  # 300000: counted from here
        _chk(s, c, 1000, dx=150)  # 200 counts = encoder_wrong: not beyond
        assert not s.active, (retract_first, faults.names(s.active))
        _chk(s, c, 1000, dx=1)
        assert _on(s, faults.ENCODER), retract_first


def test_any_positive_duty_commands_retraction_any_other_does_not():
    s, c = _safety(), _Cell()
    for _ in range(60):  # duty 1: commanded, however gently
        _chk(s, c, 1000, duty=1, dx=20)
    assert not s.active
    s, c = _safety(), _Cell()
    for _ in range(60):  # a weak extending duty (below stall_duty) while it retracts
        _chk(s, c, 1000, duty=-100, dx=20)
    assert _on(s, faults.ENCODER)


def test_motion_against_the_drive_beyond_encoder_wrong_both_ways():
    # a drive's watch starts at its first period; 200 counts against it is not beyond
    for duty in (1000, -1000):
        sign = 1 if duty > 0 else -1
        s, c = _safety(), _Cell()
        _chk(s, c, 1000, duty=duty, dx=-sign * 30, error=sign * 2000)  # the first period
        _chk(s, c, 1000, duty=duty, dx=-sign * 100, error=sign * 2000)
        _chk(s, c, 1000, duty=duty, dx=-sign * 100, error=sign * 2000)
        assert not s.active, (duty, faults.names(s.active))
        _chk(s, c, 1000, duty=duty, dx=-sign, error=sign * 2000)
        assert _on(s, faults.ENCODER), duty


# stall ------------------------------------------------------------------------------

def test_stall_after_exactly_stall_ms():
    s, c = _safety(), _Cell()
    for _ in range(29):
        _chk(s, c, 10000, duty=800, error=1000)
    _chk(s, c, 10000, duty=800, error=1000, dt=P - 1)  # 299999 us
    assert not s.active
    _chk(s, c, 10000, duty=800, error=1000, dt=1)  # 1 us: no motion in it either
    assert _on(s, faults.STALL) and not _on(s, faults.ENCODER)


def test_stall_needs_stall_duty_either_way_and_more_than_stall_error():
    for duty, error, stalls in ((400, 1000, True), (-400, -1000, True), (399, 1000, False),
                                (-399, -1000, False), (800, 201, True), (800, 200, False),
                                (-800, -201, True)):
        s, c = _safety(), _Cell()
        for _ in range(30):
            _chk(s, c, 10000, duty=duty, error=error)
        assert _on(s, faults.STALL) == stalls, (duty, error)


def test_still_means_below_stall_speed_in_whole_counts_per_second():
    # 1 count per 10 ms is 100 counts/s: exactly stall_speed, motion
    s, c = _safety(), _Cell()
    for _ in range(40):
        _chk(s, c, 10000, duty=800, dx=1, error=1000)
    assert not s.active
    # 100 counts in 1000001 us: 99.9999 counts/s, 99 in whole counts: still (one period
    # longer than stall_ms: STALL at once)
    s, c = _safety(), _Cell()
    _chk(s, c, 10000, duty=800, dx=100, error=1000, dt=1000001)
    assert _on(s, faults.STALL)


def test_a_stall_whose_tension_climbs_more_than_three_follow_is_an_encoder_fault():
    # the force 30 periods into the stall against the one at its start: 3000 counts is
    # the climb (3 x follow_n), not more; 3001 is more
    for rise, code in ((3000, faults.STALL), (3001, faults.ENCODER), (2000, faults.STALL)):
        s, c = _safety(), _Cell()
        for _ in range(29):
            _chk(s, c, 10000, duty=800, error=1000)
        _chk(s, c, 10000 + rise, duty=800, error=1000)
        assert s.active == code, (rise, faults.names(s.active))
    # only a retraction: an extending stall whose tension climbs is a stall
    s, c = _safety(), _Cell()
    for k in range(30):
        _chk(s, c, 10000 + 500 * k, duty=-800, error=-1000)
    assert s.active == faults.STALL, faults.names(s.active)


# the follow check ---------------------------------------------------------------------

def test_the_follow_check_at_the_stroke_end():
    # from home (x < 100, nothing retracting: the force there is the start) to beyond the
    # stroke's end (x > 3900) under a retraction: a rise of follow_n (1000) is enough
    s, c = _safety(), _Cell()
    _chk(s, c, 500, x=0)
    _chk(s, c, 1000, x=2000, duty=800, dx=2000)
    _chk(s, c, 1500, x=3901, duty=800, dx=1901)
    assert not s.active
    # the start is taken with nothing retracting only: a duty of 1 at home does not move it
    s, c = _safety(), _Cell()
    _chk(s, c, 500, x=0)
    _chk(s, c, 2900, x=0, duty=1)
    _chk(s, c, 3600, x=3901, duty=800, dx=3901)
    assert not s.active, faults.names(s.active)
    # judged only under a retraction: held or extending at the end, nothing yet ...
    s, c = _safety(), _Cell()
    _chk(s, c, 500, x=0)
    _chk(s, c, 500, x=3901, duty=0)
    _chk(s, c, 500, x=3901, duty=-100)
    assert not s.active
    _chk(s, c, 500, x=3901, duty=1)  # ... and any retraction at all
    assert s.active == faults.LOADCELL_STUCK


# the EMG frame-rate window -------------------------------------------------------------

def _window(s, c, frames, last_dt=P, before=0):
    """A 1 s window (99 periods and one of last_dt) with `frames` frames made in it."""
    s.frames(frames)
    for _ in range(99):
        _chk(s, c, 1000, emg_age=5000, emg_needed=True)
    _chk(s, c, 1000, dt=last_dt, emg_age=5000, emg_needed=True)


def test_emg_rate_verdict_at_exactly_one_second_30_to_75_frames_inclusive():
    for n, ok in ((29, False), (30, True), (75, True), (76, False)):
        s, c = _safety(), _Cell()
        _window(s, c, n, last_dt=P - 1)  # 999999 us: no verdict yet
        assert not s.active, n
        _chk(s, c, 1000, dt=1, emg_age=5000, emg_needed=True)
        assert _on(s, faults.EMG_RATE) != ok, n
    # the next window starts from 0: 29 frames in it, the verdict at its exact end
    s, c = _safety(), _Cell()
    _window(s, c, 30)
    _window(s, c, 29, last_dt=P - 1)
    assert not s.active
    _chk(s, c, 1000, dt=1, emg_age=5000, emg_needed=True)
    assert _on(s, faults.EMG_RATE)
    # a period with EMG not driving starts the window again from 0
    s, c = _safety(), _Cell()
    s.frames(5)
    _chk(s, c, 1000)
    _window(s, c, 29, last_dt=P - 1)
    assert not s.active
    _chk(s, c, 1000, dt=1, emg_age=5000, emg_needed=True)
    assert _on(s, faults.EMG_RATE)


def test_emg_rate_is_judged_only_while_emg_drives_and_frames_are_fresh():
    # frames at 100 Hz while EMG does not drive: no verdict
    s, c = _safety(), _Cell()
    for _ in range(150):
        s.frames(1)
        _chk(s, c, 1000, emg_age=5000, emg_needed=False)
    assert not s.active
    # a frame exactly emg_timeout old is fresh (no timeout): the rate is judged
    s, c = _safety(), _Cell()
    for _ in range(150):
        s.frames(1)
        _chk(s, c, 1000, emg_age=100000, emg_needed=True)
    assert s.active == faults.EMG_RATE, faults.names(s.active)


def test_the_soft_limit_stops_retraction_at_its_exact_count():
    s, c = _safety(), _Cell()
    c.sample(s, 59999)
    assert s.max_duty() == 1000
    c.sample(s, 60000)  # at force_soft_n: no further retraction
    assert s.max_duty() == 0 and not s.active


def test_range_faults_do_not_clear_while_the_readings_stay_bad():
    for bad in (None, -16000):  # not a number; below force_min
        s, c = _safety(), _Cell()
        for k in range(100):
            s.loadcell_sample(bad if bad is None else bad - k % 2, 0)  # not identical
            _chk(s, c, None)
        assert _on(s, faults.LOADCELL_RANGE) and not s.force_trusted(), bad
        for _ in range(51):
            _chk(s, c, 1000)
        assert not s.active


def test_taut_at_home_is_judged_with_nothing_retracting_extending_included():
    # a retraction commanded (duty 1): its own tension, no verdict; an extending or
    # holding duty (-100) with the tendon taut at "home": the count lies
    for duty, fault in ((1, False), (-100, True), (0, True)):
        s, c = _safety(), _Cell()
        for _ in range(21):
            _chk(s, c, 5000, x=0, duty=duty)
        assert _on(s, faults.ENCODER) == fault, duty


def test_stall_speed_whole_counts_on_the_real_drive_train():
    # 200.5 counts/mm: stall_speed 100.25 counts/s; 1 count in 9925 us is 100.76 counts/s,
    # 100 in whole counts: below 100.25, still
    s = Safety(dict(DEFAULTS, loadcell_counts_per_n=CPN), 200.5)
    c = _Cell()
    for _ in range(40):
        _chk(s, c, 10000, dt=9925, duty=800, dx=1, error=1000)
    assert _on(s, faults.STALL)


def test_the_follow_start_is_the_last_force_strictly_below_home_with_nothing_retracting():
    # an extending duty at home (x < 100) takes the start as well as duty 0 ...
    s, c = _safety(), _Cell()
    _chk(s, c, 500, x=0)
    _chk(s, c, 2000, x=0, duty=-100)
    _chk(s, c, 2500, x=3901, duty=800, dx=3901)  # 500 above the start: stuck
    assert s.active == faults.LOADCELL_STUCK
    # ... x = 100 (the home count itself) does not
    s, c = _safety(), _Cell()
    _chk(s, c, 500, x=0)
    _chk(s, c, 2000, x=100)
    _chk(s, c, 2500, x=3901, duty=800, dx=3801)  # 2000 above the start at x 0: fine
    assert not s.active


def test_the_follow_check_waits_for_beyond_the_stroke_end():
    # stroke 20 mm: its end is 19.5 mm = 3900 counts, judged beyond it only
    s, c = _safety(), _Cell()
    _chk(s, c, 500, x=0)
    _chk(s, c, 500, x=3750, duty=800, dx=3750)  # 18.75 mm: slack over an object, maybe
    _chk(s, c, 500, x=3900, duty=800, dx=150)
    assert not s.active
    _chk(s, c, 500, x=3901, duty=800, dx=1)
    assert s.active == faults.LOADCELL_STUCK


def test_the_emg_rate_window_ends_past_one_second_too():
    # 30 ms periods: the window ends at 1020000 us, not exactly at 1 s
    s, c = _safety(), _Cell()
    s.frames(29)
    for _ in range(33):
        _chk(s, c, 1000, dt=30000, emg_age=5000, emg_needed=True)
    assert not s.active  # 990000 us
    _chk(s, c, 1000, dt=30000, emg_age=5000, emg_needed=True)
    assert _on(s, faults.EMG_RATE)  # 29 frames in 1.02 s: 28.4 Hz


def test_a_stall_clears_only_with_the_motor_off():
    s, c = _safety(), _Cell()
    for _ in range(30):
        _chk(s, c, 10000, duty=800, error=1000)
    assert s.active == faults.STALL
    for _ in range(100):  # the release extending (no error left to stall on): still held
        _chk(s, c, 10000, duty=-500)
    assert s.active == faults.STALL
    for _ in range(50):
        _chk(s, c, 10000, duty=0)
    assert not s.active


def test_force_hard_does_not_clear_on_the_last_good_reading_while_the_cell_is_bad():
    # 20 N was the last usable reading, then nothing usable: FORCE_HARD's condition (a
    # reading below 30 N) cannot hold on a stale value, however long
    s, c = _safety(), _Cell()
    c.sample(s, 80000)
    c.sample(s, 20000)
    for _ in range(100):
        s.loadcell_sample(None, 0)
        _chk(s, c, None)
    assert _on(s, faults.FORCE_HARD | faults.LOADCELL_RANGE)
    # nor LOADCELL_RANGE in one period as long as fault_clear_ms
    s, c = _safety(), _Cell()
    s.loadcell_sample(None, 0)
    _chk(s, c, None, dt=500000)
    assert _on(s, faults.LOADCELL_RANGE)
