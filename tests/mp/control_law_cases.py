"""Known answers for the control law (core.pid, core.tendon, core.intent): each value below
is worked out by hand from the module's equations, in its own fixed point, so a changed
operator, bound or constant changes an answer (issue 14: branch coverage and mutants).
"""
from fakeboard import raises

from core import intent
from core.pid import ONE, PID
from core.tendon import Tendon

# PID(kp, ki, kd, dt=0.01): kp * ONE, ki * dt * ONE and kd / dt * ONE fixed-point units
# per unit of error; ONE = 16384 units per output unit. ki = 100 gives ki_dt = ONE: the
# integral grows by one output unit per period and unit of error.


def test_pid_fixed_point_is_one_unit_in_16384():
    assert ONE == 16384
    below = PID(16383 / 16384, 0.0, 0.0, 0.01, -100, 100)  # kp: 16383 units
    assert below.kp == 16383
    assert below.step(1, 0) == 0 and below.step(-1, 0) == 0  # 0.99994: truncated to 0
    assert below.step(2, 0) == 1 and below.step(-2, 0) == -1  # 1.99988
    one = PID(1.0, 0.0, 0.0, 0.01, -100, 100)
    assert one.step(1, 0) == 1 and one.step(-1, 0) == -1
    assert one.step(100, 0) == 100 and one.step(101, 0) == 100  # clamped at u_max
    assert one.step(-100, 0) == -100 and one.step(-101, 0) == -100
    g = PID(2.0, 3.0, 4.0, 0.01, -1000, 1000)
    assert (g.kp, g.ki_dt, g.kd_dt) == (32768, 492, 6553600)  # 3*0.01*ONE = 491.52


def test_pid_fresh_and_reset_start_from_the_given_measurement():
    p = PID(0.0, 0.0, 1.0, 0.01, -100, 100)  # derivative only: kd/dt = 100 per count
    assert p.step(0, 0) == 0  # fresh: no motion yet, no derivative kick
    assert p.step(0, -1) == 100  # moved by -1: +100 (derivative on measurement)
    p.reset(5)
    assert p.step(0, 5) == 0
    assert p.step(0, 6) == -100
    q = PID(0.0, 100.0, 0.0, 0.01, -100, 100)
    q.step(3, 0)
    q.reset(0)  # the integral goes too
    assert q.step(0, 0) == 0


def test_pid_integrates_while_saturated_only_towards_unwinding():
    # high: the derivative saturates the output while the error is negative; the integral
    # still moves (it unwinds), so the next periods are driven by it: -50, then -100
    p = PID(0.0, 100.0, 1.0, 0.01, -100, 100)
    p.reset(100)
    assert [p.step(0, 50), p.step(0, 50), p.step(0, 50), p.step(0, 50)] == [100, -50, -100,
                                                                           -100]
    # low: symmetric
    p = PID(0.0, 100.0, 1.0, 0.01, -100, 100)
    p.reset(-100)
    assert [p.step(0, -50), p.step(0, -50), p.step(0, -50)] == [-100, 50, 100]
    # saturated in the direction of the error: the integral is frozen (no windup)
    p = PID(10.0, 100.0, 0.0, 0.01, -100, 100)
    for _ in range(50):
        assert p.step(50, 0) == 100
    assert p.step(0, 0) == 0  # nothing integrated while clamped at +100
    p = PID(10.0, 100.0, 0.0, 0.01, -100, 100)
    for _ in range(50):
        assert p.step(-50, 0) == -100
    assert p.step(0, 0) == 0


def test_pid_integral_is_clamped_to_the_output_range():
    p = PID(0.0, 100.0, 0.0, 0.01, -100, 100)
    assert [p.step(50, 0) for _ in range(5)] == [0, 50, 100, 100, 100]
    # the integral stopped at exactly +100 units: 2 periods of -50 bring it to 0
    assert [p.step(-50, 0) for _ in range(3)] == [100, 50, 0]
    p = PID(0.0, 100.0, 0.0, 0.01, -100, 100)
    assert [p.step(-50, 0) for _ in range(5)] == [0, -50, -100, -100, -100]
    assert [p.step(50, 0) for _ in range(3)] == [-100, -50, 0]
    # against a per-call clamp (the tendon's max_duty): the integral is held to it too
    p = PID(0.0, 100.0, 0.0, 0.01, -100, 100)
    assert [p.step(50, 0, -100, 20) for _ in range(3)] == [0, 20, 20]
    assert p.step(0, 0) == 20  # the integral sits at 20, not 100
    p = PID(0.0, 100.0, 0.0, 0.01, -100, 100)
    assert [p.step(-50, 0, -30, 100) for _ in range(3)] == [0, -30, -30]
    assert p.step(0, 0) == -30


def test_pid_per_call_limits_and_refused_arguments():
    p = PID(1.0, 0.0, 0.0, 0.01, -100, 100)
    assert p.step(50, 0, -100, 0) == 0  # retraction forbidden: no positive duty
    assert p.step(50, 0) == 50  # the constructor's limits again
    assert p.step(-50, 0, -20, 0) == -20
    assert p.step(-50, 0, None, 0) == -50
    assert p.step(50, 0, -100, None) == 50
    raises(ValueError, PID, 1, 1, 1, 0.0, -1, 1)
    raises(ValueError, PID, 1, 1, 1, -0.01, -1, 1)
    raises(ValueError, PID, 1, 1, 1, 0.01, 5, 5)
    raises(ValueError, PID, 1, 1, 1, 0.01, 6, 5)
    PID(1, 1, 1, 0.01, 4, 5)  # the least valid range


def test_tendon_targets_are_permille_of_the_stroke_in_counts():
    t = Tendon(200.0, 20.0, 100, 300.0, 600.0, 4.0)
    assert t.stroke_counts == 4000 and t.home_band == 60.0
    for share, want in ((0, 0), (1, 4), (500, 2000), (999, 3996), (1000, 4000),
                        (1001, 4000), (5000, 4000), (-1, 0), (-700, 0)):
        t.set_share(share)
        assert t.target == want, (share, t.target)
    t.set_stroke(12.34)
    assert t.stroke_counts == 2468  # round(12.34 * 200)
    t.set_share(333)
    assert t.target == 821  # 333 * 2468 // 1000 = 821.8
    raises(ValueError, Tendon, 200.0, 0.0, 100, 1.0, 1.0, 1.0)
    raises(ValueError, Tendon, 200.0, -1.0, 100, 1.0, 1.0, 1.0)
    assert Tendon(200.0, 0.001, 100, 1.0, 1.0, 1.0).stroke_counts == 0


def test_tendon_gains_per_mm_and_the_home_band():
    # kp 200 permille per mm, 200 counts per mm: 1 permille per count
    t = Tendon(200.0, 20.0, 100, 200.0, 0.0, 0.0)
    assert t.pid.kp == ONE and t.pid.ki_dt == 0 and t.pid.kd_dt == 0
    t.zero_here(1000)
    assert t.measure(1000) == 0 and t.x == 0
    assert t.measure(1061) == 61  # counts from the zero
    assert t.step() == -61  # target 0, 61 counts out: extend, 1 permille per count
    assert t.measure(1060) == 60
    assert t.step() == 0  # within the home band (60 counts = 0.3 mm): off
    t.set_share(10)  # 40 counts
    t.measure(1000)
    assert t.step() == 40
    assert t.step(20) == 20  # safety's limit
    assert t.step(0) == 0
    t.set_share(1000)
    assert t.step() == 1000 and t.step(999) == 999
    t2 = Tendon(200.0, 20.0, 100, 200.0, 0.0, 40.0)  # kd 40/mm: 0.2 per count, / dt
    assert t2.pid.kd_dt == round(0.2 / 0.01 * ONE)
    t2.measure(-30)  # below home with a release target: off, and the PID follows x
    assert t2.step() == 0
    t2.set_share(250)  # 1000 counts
    assert t2.step() == 1000  # from -30: no derivative kick since the PID was reset there


def test_tendon_stroke_rate_sets_the_pid_period():
    t = Tendon(100.0, 10.0, 50, 0.0, 100.0, 0.0)  # ki 100/mm = 1 per count s, dt 0.02
    assert t.pid.ki_dt == round(1.0 * 0.02 * ONE)



def test_tendon_before_and_after_zeroing():
    # a new tendon: at home (x 0, target 0) with no zero yet, so counts pass through as is
    t = Tendon(100.0, 10.0, 100, 300.0, 0.0, 0.0)
    assert (t.x, t.target) == (0, 0)
    assert t.measure(500) == 500 and t.measure(-7) == -7
    t.measure(500)
    t.zero_here(500)  # home here: x is 0 at once, before the next measure
    assert t.x == 0 and t.measure(500) == 0 and t.measure(530) == 30


def test_tendon_zeroing_resets_the_derivative_at_zero():
    # kd 40/mm at 200 counts/mm: 0.2 per count, / dt 0.01 = 20 permille per count of motion
    t = Tendon(200.0, 20.0, 100, 0.0, 0.0, 40.0)
    t.measure(300)
    t.set_share(500)
    t.step()  # the PID has seen x = 300
    t.zero_here(300)
    t.measure(300)  # x = 0: no motion since the zero, so no derivative term at all
    assert t.step() == 0
    assert t.step() == 0  # still no motion
    t.measure(301)  # one count of retraction in a period: -20
    assert t.step() == -20


def test_tendon_a_one_count_target_is_driven_not_switched_off():
    # off only with a release target (<= 0); 1 count of target is a retraction to make:
    # stroke 1000 counts, 1 permille = 1 count; kp 300/mm / 100 counts/mm = 3 per count
    t = Tendon(100.0, 10.0, 100, 300.0, 0.0, 0.0)
    t.zero_here(0)
    t.set_share(1)
    assert t.target == 1
    t.measure(0)
    assert t.step() == 3


def test_tendon_extends_at_exactly_full_duty():
    # a large error either way saturates at +-DUTY_MAX (1000), never beyond
    t = Tendon(200.0, 20.0, 100, 200.0, 0.0, 0.0)  # 1 permille per count
    t.zero_here(0)
    t.measure(3000)  # 15 mm out, release target: -3000 clamped
    assert t.step() == -1000
    t.set_share(1000)
    t.measure(0)
    assert t.step() == 1000

def test_median_filter_edges():
    raises(ValueError, intent.MedianFilter, 0)
    raises(ValueError, intent.MedianFilter, -3)
    f = intent.MedianFilter(3)
    assert f.median2() == 0 and not f.full()
    f.push(7)
    assert f.median2() == 14 and not f.full()
    f.push(1)
    assert f.median2() == 8  # (1 + 7)
    f.push(4)
    assert f.full() and f.median2() == 8  # 2 * 4
    f.push(1000)  # drops 7: {1, 4, 1000}
    assert f.median2() == 8
    f.push(1000)  # drops 1: {4, 1000, 1000}
    assert f.median2() == 2000
    f.push(0)  # drops 4: {1000, 1000, 0}
    assert f.median2() == 2000
    f.reset()
    assert f.median2() == 0 and not f.full()
    f.push(5)
    assert f.median2() == 10
    one = intent.MedianFilter(1)
    one.push(3)
    one.push(9)
    assert one.full() and one.median2() == 18


def test_median_filter_with_repeated_values_removes_only_the_oldest():
    f = intent.MedianFilter(4)
    for v in (5, 5, 9, 5):
        f.push(v)
    assert f.median2() == 10  # {5, 5, 5, 9}
    f.push(9)  # drops one 5: {5, 5, 9, 9}
    assert f.median2() == 14
    f.push(9)  # drops a 5: {5, 9, 9, 9}
    assert f.median2() == 18
    f.push(0)  # the ring holds 9, 9, 9, 5 oldest first from its third slot: drops a 9
    assert f.median2() == 14  # {0, 5, 9, 9}


class _Permille:
    """A backend with the integer permille() the compact forest and native modules have."""

    def __init__(self, q):
        self.q = q

    def __call__(self, x):
        raise AssertionError("score() must not be asked when permille() exists")

    def permille(self, x):
        return self.q


def test_classifier_permille_backends_and_the_open_index():
    assert intent.Classifier(_Permille(700), 1).p_open([0]) == 700
    assert intent.Classifier(_Permille(700), 0).p_open([0]) == 300  # P(class 0) = open
    assert intent.Classifier(_Permille(0), 0).p_open([0]) == 1000
    assert intent.Classifier(_Permille(1000), 0).p_open([0]) == 0
    assert intent.Classifier(_Permille(1200), 1).p_open([0]) == 1000  # clamped
    assert intent.Classifier(_Permille(-5), 1).p_open([0]) == 0
    assert intent.Classifier(_Permille(1001), 1).p_open([0]) == 1000
    assert intent.Classifier(_Permille(999), 1).p_open([0]) == 999
    assert intent.Classifier(_Permille(1), 1).p_open([0]) == 1
    # score() backends: P(open) rounded half up to permille
    c = intent.Classifier(lambda x: [1.0 - x[0], x[0]], 1)
    assert c.p_open([0.0]) == 0 and c.p_open([1.0]) == 1000
    assert c.p_open([0.0005]) == 1 and c.p_open([0.00049]) == 0
    assert c.p_open([0.9996]) == 1000 and c.p_open([0.9994]) == 999



def test_classifier_clamps_one_below_zero_and_intent_starts_at_zero():
    assert intent.Classifier(_Permille(-1), 1).p_open([0]) == 0  # the clamp's edge
    assert intent.Classifier(_Permille(1001), 0).p_open([0]) == 0  # 1000 - 1001 = -1
    it = intent.Intent(intent.Classifier(_Permille(700), 1), 3, 600, 600)
    assert (it.p_open, it.p_open2, it.command) == (0, 0, intent.CLOSE)  # telemetry's first
    it.step([0])
    assert (it.p_open, it.p_open2) == (700, 1400)
    it.reset()
    assert (it.p_open, it.p_open2, it.command) == (0, 0, intent.CLOSE)


def test_window_frames_rounds_half_up_and_is_at_least_one_frame():
    assert intent.window_frames(0.5, 50) == 25
    assert intent.window_frames(0.25, 50) == 13  # 12.5 (exact in binary) rounds up
    assert intent.window_frames(0.24, 50) == 12
    assert intent.window_frames(0.02, 50) == 1
    assert intent.window_frames(0.009, 50) == 1  # 0.45 frames: at least one
    assert intent.window_frames(0.0, 50) == 1
    assert intent.window_frames(-0.1, 50) == 1  # whatever it is given

def test_thresholds_bounds_and_boundaries():
    for lo, hi in ((0, 0), (1000, 1000), (0, 1000)):
        intent.Thresholds(lo, hi)
    for bad in ((-1, 500), (500, -1), (1001, 500), (500, 1001)):
        raises(ValueError, intent.Thresholds, bad[0], bad[1])
    th = intent.Thresholds(700, 400)  # doubled: OPEN from 1400, CLOSE up to 1200
    prev = 7  # whatever the caller held: returned when neither fires
    assert th.decide(1400, prev) == intent.OPEN  # p_open at L_O: open
    assert th.decide(1399, prev) == prev  # half a permille below: hold
    assert th.decide(1201, prev) == prev
    assert th.decide(1200, prev) == intent.CLOSE  # p_close at L_C: close
    assert th.decide(0, prev) == intent.CLOSE and th.decide(2000, prev) == intent.OPEN
    both = intent.Thresholds(300, 300)  # overlapping: CLOSE wins where both fire
    assert both.decide(1000, prev) == intent.CLOSE
    assert both.decide(1400, prev) == intent.CLOSE  # p_close 300 >= 300
    assert both.decide(1401, prev) == intent.OPEN


def test_pid_output_exactly_at_the_clamp_still_integrates():
    # kp 1/count, ki_dt 1/count: 50 + 50 reaches u_max exactly (not beyond): the integral
    # keeps what it gained, so the next period with no error still drives 100
    p = PID(1.0, 100.0, 0.0, 0.01, -100, 100)
    assert [p.step(50, 0), p.step(50, 0), p.step(0, 0)] == [50, 100, 100]
    p = PID(1.0, 100.0, 0.0, 0.01, -100, 100)
    assert [p.step(-50, 0), p.step(-50, 0), p.step(0, 0)] == [-50, -100, -100]


def test_pid_unwinds_by_one_count_of_error_while_saturated():
    # saturated by the derivative, the error one count against it: the integral takes it
    p = PID(0.0, 100.0, 1.0, 0.01, -100, 100)
    p.reset(100)
    assert p.step(0, 1) == 100 and p.step(0, 1) == -1
    p = PID(0.0, 100.0, 1.0, 0.01, -100, 100)
    p.reset(-100)
    assert p.step(0, -1) == -100 and p.step(0, -1) == 1


def test_pid_truncates_one_fixed_point_unit_to_zero_both_ways():
    p = PID(1 / 16384, 0.0, 0.0, 0.01, -100, 100)  # one unit per count
    assert p.kp == 1
    assert p.step(-1, 0) == 0 and p.step(1, 0) == 0 and p.step(0, 0) == 0
    assert p.step(-16384, 0) == -1 and p.step(-16383, 0) == 0 and p.step(16384, 0) == 1
