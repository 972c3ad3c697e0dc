"""core.release and core.homing at the exact edge of each of their times and limits, under
CPython and MicroPython (their rules in the large: safety_cases). Apart from safety_cases
so that module still fits the MicroPython unix port's 192 KiB heap with its app cases."""
from core import config, release
from core.homing import Homing

_CPM = 200.0  # encoder counts per mm (the fake board's)

# core.release at the exact edge of each of its times and limits: 200 counts/mm, the
# defaults (release_ms 3000, release_confirm_ms 200, slack 3 N), 21894 load-cell counts/N:
# home 60 counts (0.3 mm), slack 65682 counts, "worse" int(5 N) = 109470 counts, "moved"
# int(0.5 mm) = 100 counts, the drive judged from 300000 us on

def _r():
    return release.Release(dict(config.DEFAULTS), _CPM)


def test_release_states_are_three_and_a_new_release_drives():
    assert len({release.DRIVING, release.RELEASED, release.DROPPED}) == 3
    assert _r().state == release.DRIVING


def test_release_confirms_after_exactly_release_confirm_ms_of_agreement():
    r = _r()
    for restart in (False, True):
        if restart:
            r.restart()
        for _ in range(19):
            assert r.step(10000, 0, True, 1000, True) == 0  # home: not pressing the stop
        r.step(9999, 0, True, 1000, True)  # 199999 us
        assert r.state == release.DRIVING, restart
        r.step(1, 0, True, 1000, True)
        assert r.state == release.RELEASED, restart
    # a period without agreement starts the confirmation again from 0
    r.restart()
    for _ in range(5):
        r.step(10000, 0, True, 1000, True)
    assert r.step(10000, 0, True, 100000, True) == -800  # taut again: drive on
    for _ in range(19):
        r.step(10000, 0, True, 1000, True)
    r.step(9999, 0, True, 1000, True)
    assert r.state == release.DRIVING
    r.step(1, 0, True, 1000, True)
    assert r.state == release.RELEASED
    # 15 ms periods pass 200 ms at the 14th
    r = _r()
    for _ in range(13):
        r.step(15000, 0, True, 1000, True)
    assert r.state == release.DRIVING
    r.step(15000, 0, True, 1000, True)
    assert r.state == release.RELEASED


def test_release_home_and_slack_at_their_exact_counts():
    for x, enc, f, fok, released in ((60, True, 0, False, True),  # the home count itself
                                     (61, True, 0, False, False),
                                     (0, False, 65681, True, True),  # 1 count below slack
                                     (0, False, 65682, True, False),  # at slack: taut
                                     (0, False, 43788, True, True)):  # 2 N
        r = _r()
        for _ in range(25):
            r.step(10000, x, enc, f, fok)
        assert (r.state == release.RELEASED) == released, (x, f)
    # at the home count with the force still high: driving on, not a drive that cannot move
    r = _r()
    for _ in range(40):
        assert r.step(10000, 60, True, 100000, True) == -800
    assert r.state == release.DRIVING


def test_release_drops_the_clutch_after_exactly_release_ms():
    r = _r()
    for restart in (False, True):
        if restart:
            r.restart()
        for _ in range(299):
            r.step(10000, 0, False, 0, False)
        r.step(9999, 0, False, 0, False)  # 2999999 us
        assert r.state == release.DRIVING, restart
        assert r.step(1, 0, False, 0, False) == 0  # the clutch opens: the motor off
        assert r.state == release.DROPPED, restart
        assert r.step(10000, 0, False, 0, False) == 0
    r = _r()
    for _ in range(428):  # 7 ms periods: 2996000 us, then 3003000
        r.step(7000, 0, False, 0, False)
    assert r.state == release.DRIVING
    r.step(7000, 0, False, 0, False)
    assert r.state == release.DROPPED


def test_release_tension_rising_more_than_5_n_after_300_ms():
    # f0 = 20000 at the first step; judged from driven >= 300000 us
    for rise, dropped in ((109470, False), (109471, True)):
        r = _r()
        r.step(10000, 0, False, 20000, True)
        for _ in range(28):
            r.step(10000, 0, False, 20000 + 3 * rise, True)  # not judged before 300 ms
        r.step(10000, 0, False, 20000 + rise, True)  # 300000 us
        for _ in range(10):
            r.step(10000, 0, False, 20000 + rise, True)
        assert (r.state == release.DROPPED) == dropped, rise
    r = _r()
    r.step(10000, 0, False, 20000, True)
    for _ in range(28):
        r.step(10000, 0, False, 500000, True)
    r.step(9999, 0, False, 500000, True)  # 299999 us
    assert r.state == release.DRIVING
    r.step(1, 0, False, 500000, True)
    assert r.state == release.DROPPED
    r = _r()
    for _ in range(42):  # 7 ms periods: 294000 us, then 301000
        r.step(7000, 0, False, 20000 if r.driven == 0 else 500000, True)
    assert r.state == release.DRIVING
    r.step(7000, 0, False, 500000, True)
    assert r.state == release.DROPPED


def test_release_that_moves_less_than_half_a_mm_in_300_ms():
    # from x0 = 1000 counts: 100 counts out is enough, 99 is not
    for x_end, dropped in ((900, False), (901, True)):
        r = _r()
        for k in range(40):
            r.step(10000, max(x_end, 1000 - 10 * k), True, 0, False)
        assert (r.state == release.DROPPED) == dropped, x_end


# core.homing at the exact edge of each rule: 200 counts/mm and the defaults (home_duty
# 400, home_still_ms 200, home_timeout_ms 6000, encoder_wrong_mm 1: 200 counts)

def _h():
    h = Homing(dict(config.DEFAULTS), 200.0)
    h.begin(1000)
    return h


def test_homing_ends_after_exactly_home_still_ms_without_motion():
    for jitter in (0, 1, -1):  # a resting quadrature count may dither by one
        h = _h()
        for k in range(19):
            assert h.step(10000, 1000 + (jitter if k % 2 else 0)) == -400
        assert h.step(9999, 1000) == -400 and h.running  # still 199999 us
        assert h.step(1, 1000) == 0 and not h.running, jitter
        assert not h.late and not h.reversed and h.travel == 0
    # motion (two counts or more) starts the still time again from 0
    h = _h()
    for _ in range(10):
        h.step(10000, 1000)
    h.step(10000, 998)  # two counts out: motion
    for _ in range(19):
        h.step(10000, 998)
    h.step(9999, 998)
    assert h.running
    h.step(1, 998)
    assert not h.running and h.travel == 2 and not h.late
    # 15 ms periods pass 200 ms at the 14th
    h = _h()
    for _ in range(13):
        h.step(15000, 1000)
    assert h.running
    h.step(15000, 1000)
    assert not h.running


def test_homing_moving_two_counts_a_period_is_not_still_and_ends_late():
    h = _h()
    counts = 1000
    n = 0
    while h.running:
        counts -= 2
        h.step(10000, counts)
        n += 1
    assert h.late and n == 600 and h.travel == 1200  # 6 s of 10 ms
    # the timeout at exactly 6000000 us, and past it with 7 ms periods
    h = _h()
    counts = 1000
    for _ in range(599):
        counts -= 2
        h.step(10000, counts)
    h.step(9999, counts - 2)  # 5999999 us
    assert h.running
    h.step(1, counts - 4)
    assert not h.running and h.late
    h = _h()
    counts = 1000
    for _ in range(857):  # 5999000 us
        counts -= 2
        h.step(7000, counts)
    assert h.running
    h.step(7000, counts - 2)  # 6006000
    assert not h.running and h.late


def test_homing_reversed_beyond_exactly_encoder_wrong():
    h = _h()
    assert h.step(10000, 1200) == -400 and h.running  # 200 counts the wrong way: not beyond
    assert h.step(10000, 1201) == 0  # 201: reversed, the motor off at once
    assert h.reversed and not h.running and not h.late
    h = _h()
    assert h.step(10000, 1201) == 0 and h.reversed  # at the first step: never moved out
    assert not h.late and h.travel == 0
