from fakeboard import raises

from core import faults
from core.config import DEFAULTS
from core.pid import PID
from core.safety import Safety
from core.tendon import Tendon


def test_pid_no_derivative_kick_on_setpoint_step():
    p = PID(1.0, 0.0, 10.0, 0.01, -100, 100)
    p.reset(0.0)
    assert p.step(5.0, 0.0) == 5.0  # a setpoint step moves only P


def test_pid_clamps_and_does_not_wind_up():
    p = PID(10.0, 100.0, 0.0, 0.01, -100, 100)
    p.reset(0.0)
    for _ in range(500):
        assert p.step(50.0, 0.0) == 100
    # saturated for 5 s: the integral must not have grown past the clamp
    u = p.step(0.0, 1.0)
    assert u < 0, u
    raises(ValueError, PID, 1, 1, 1, 0.0, -1, 1)


def test_pid_integral_removes_steady_error():
    p = PID(2.0, 20.0, 0.0, 0.01, -1000, 1000)
    y = 0.0
    for _ in range(3000):
        u = p.step(10.0, y)
        y += 0.01 * (u - 5.0 * y)  # plant with a load: needs u = 5 y at rest
    assert abs(y - 10.0) < 0.05, y


def test_tendon_off_at_home_and_forbid_retract():
    t = Tendon(200.0, 20.0, 100, 300.0, 600.0, 4.0)
    t.zero_here(1000)
    assert t.measure(1000) == 0.0
    assert t.step() == 0  # released at home: motor off, not pushing the stop
    t.set_fraction(1.0)
    assert t.target == 20.0
    assert t.step() > 0
    assert t.step(max_duty=0) <= 0
    t.set_fraction(3.0)
    assert t.target == 20.0
    raises(ValueError, Tendon, 200.0, 0.0, 100, 1, 1, 1)


def _safety():
    cfg = dict(DEFAULTS)
    return Safety(cfg), cfg


def test_soft_limit_blocks_retraction_only():
    s, cfg = _safety()
    s.loadcell_sample(int(65 * 1000), 0, 0, 1000.0)
    assert not s.safe()
    assert s.max_duty() == 0
    s.loadcell_sample(int(30 * 1000), 100, 0, 1000.0)
    assert s.max_duty() == 1000


def test_hard_limit_trips_and_clears_after_hold():
    s, cfg = _safety()
    s.loadcell_sample(80000, 0, 0, 1000.0)
    assert s.active & faults.FORCE_HARD and s.safe()
    t = 0
    s.loadcell_sample(20000, t, 0, 1000.0)  # below half the soft limit: clearing starts
    while t < 490000:
        t += 10000
        s.loadcell_sample(20000, t, 0, 1000.0)
        s.check(t, 0, 0.0, 0.0, 0, False)
        assert s.safe()
    t += 20000
    s.loadcell_sample(20000, t, 0, 1000.0)
    s.check(t, 0, 0.0, 0.0, 0, False)
    assert not s.active & faults.FORCE_HARD


def test_non_numeric_and_saturated_cell_are_range_faults():
    for bad in (None, "12", 1.5, float("nan"), 0x7FFFFF, -0x800000):
        s, cfg = _safety()
        assert s.loadcell_sample(bad, 0, 0, 1000.0) is False
        assert s.active & faults.LOADCELL_RANGE, bad
        assert s.max_duty() == 0
    s, cfg = _safety()
    assert s.loadcell_sample(-40000, 0, 0, 1000.0) is False  # -40 N: pushing rope
    assert s.active & faults.LOADCELL_RANGE


def test_silent_cell_after_timeout():
    s, cfg = _safety()
    s.loadcell_sample(0, 0, 0, 1000.0)
    s.check(60000, 0, 0.0, 0.0, 0, False)
    assert not s.active & faults.LOADCELL_SILENT
    s.check(60001, 0, 0.0, 0.0, 0, False)
    assert s.active & faults.LOADCELL_SILENT


def test_stall_needs_drive_error_and_no_motion_for_stall_ms():
    s, cfg = _safety()
    s.loadcell_sample(0, 0, 0, 1000.0)
    t = 0
    while t < 290000:
        s.loadcell_sample(0, t, 0, 1000.0)
        s.check(t, 800, 0.0, 5.0, 0, False)
        t += 10000
    assert not s.active & faults.STALL
    s.loadcell_sample(0, t, 0, 1000.0)
    s.check(t + 10000, 800, 0.0, 5.0, 0, False)
    assert s.active & faults.STALL
    s2, cfg = _safety()
    for k in range(100):  # holding against the hand at the target is not a stall
        s2.loadcell_sample(0, k * 10000, 0, 1000.0)
        s2.check(k * 10000, 800, 0.0, 0.2, 0, False)
    assert not s2.active & faults.STALL


def test_emg_timeout_and_settle():
    s, cfg = _safety()
    s.loadcell_sample(0, 0, 0, 1000.0)
    s.check(0, 0, 0.0, 0.0, 100000, True)
    assert not s.active & faults.EMG_TIMEOUT
    s.check(10000, 0, 0.0, 0.0, 100001, True)
    assert s.active & faults.EMG_TIMEOUT
    t = 20000
    while t < 20000 + 490000:  # not yet settled
        s.loadcell_sample(0, t, 0, 1000.0)
        s.check(t, 0, 0.0, 0.0, 5000, True)
        assert s.active & faults.EMG_TIMEOUT
        t += 10000
    while t < 20000 + 510000:
        s.loadcell_sample(0, t, 0, 1000.0)
        s.check(t, 0, 0.0, 0.0, 5000, True)
        t += 10000
    assert not s.active & faults.EMG_TIMEOUT
    s.check(t, 0, 0.0, 0.0, None, False)  # not needed (button mode): no fault
    assert not s.active & faults.EMG_TIMEOUT
